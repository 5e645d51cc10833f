"""Per-rollout results (`hvs_jax.results`): units in the column names, blank / null / NaN for an
undefined value, rounded numbers; `load_results` for the folder of every command that writes
rows; and the README's "Loading results" snippet, run on a sweep. No loop is compiled: metrics
are made by hand or by the fake batch of tests/_fake_batch.py."""

import csv
import re
import runpy
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import hvs_jax
from hvs_jax import _files, cli, loop, results
from hvs_jax.config import ConfigError

sys.path.insert(0, str(Path(__file__).parent))
from _fake_batch import fake_run_batch  # noqa: E402

README = Path(__file__).resolve().parents[1] / "README.md"


def metrics_of(success, **fields) -> dict:
    """Metrics of (1 mode, n rollouts) as servo.run returns them: every field, zeros unless given."""
    n = len(success)
    m = {k: np.zeros((1, n)) for k in loop.Metrics.__dataclass_fields__}
    m["success"] = np.array([success], bool)
    m["failed"] = np.zeros((1, n), bool)
    for k, v in fields.items():
        m[k] = np.array([v])
    return m


def test_undefined_values_are_none_and_numbers_are_rounded():
    m = metrics_of(
        [True, False],
        time_to_goal_s=np.float32([9.2, 25.0]),  # float32 9.2 is 9.200000286102295
        iterations=[7, 30],
        accuracy_m=np.float32([0.0123456, 1.0]),
        final_distance_m=[0.0031234, 0.2],
        min_distance_m=[0.0, 0.05],
    )
    rows = results.rollout_rows("bullseye", m, ["hybrid"], ["a", "b"], seed=3, criterion="aim")
    ok, failed = rows
    assert ok["time_to_goal_s"] == 9.2 and ok["iterations"] == 7 and ok["accuracy_mm"] == 12.35
    assert ok["final_distance_mm"] == 3.12 and ok["seed"] == 3 and ok["label"] == "a" and ok["case"] == 0
    for col in results.SUCCESS_ONLY:  # exist only for a successful action
        assert failed[col] is None
    assert failed["min_distance_mm"] == 50.0
    for col in results.HAND_COLUMNS:  # the bulls-eye releases nothing
        assert ok[col] is None and failed[col] is None


def test_a_touch_has_no_accuracy_and_the_hand_its_release():
    ball = results.rollout_rows("ball", metrics_of([True], accuracy_m=[0.036]), ["hybrid"], ["w"], 0, "touch")[0]
    assert ball["accuracy_mm"] is None  # tip to the ball's centre: not the paper's accuracy
    hand = metrics_of([True, False], released=[1, 0], release_s=np.float32([12.34, 40.0]), within_3cm=[1, 0])
    a, b = results.rollout_rows("hand", hand, ["hybrid"], ["1", "2"], 0, "deliver")
    assert a["released"] == 1 and a["release_s"] == 12.34 and a["within_3cm"] == 1 and a["accuracy_mm"] == 0.0
    assert b["released"] == 0 and b["release_s"] is None  # no release, no release time


def test_blank_in_the_csv_null_in_parquet_nan_in_pandas(tmp_path):
    m = metrics_of([True, False], time_to_goal_s=[5.0, 25.0], iterations=[4, 9], accuracy_m=[0.01, 0.5])
    rows = results.rollout_rows("bullseye", m, ["hybrid"], ["a", "b"], 0, "aim")
    _files.mark_folder(tmp_path, "run")
    results.write(rows, tmp_path)
    with open(tmp_path / "results.csv") as f:
        got = list(csv.DictReader(f))
    assert list(got[0]) == results.COLUMNS
    assert got[0]["time_to_goal_s"] == "5.0" and got[1]["time_to_goal_s"] == "" and got[1]["iterations"] == ""
    table = pq.read_table(tmp_path / "results.parquet")
    assert table.column("time_to_goal_s").to_pylist() == [5.0, None]
    assert table.column("iterations").to_pylist() == [4, None]
    table1 = tmp_path / "table1"  # hvs table1 writes the same per-rollout files
    table1.mkdir()
    _files.mark_folder(table1, "table1")
    results.write(rows, table1)
    assert hvs_jax.load_results(table1).attrs["command"] == "table1" and len(hvs_jax.load_results(table1)) == 2
    df = hvs_jax.load_results(tmp_path)
    assert df["time_to_goal_s"].iloc[0] == 5.0 and np.isnan(df["time_to_goal_s"].iloc[1])
    assert np.isnan(df["iterations"].iloc[1]) and df["success"].dtype == bool
    assert df.attrs["command"] == "run" and df.attrs["summary"] is None  # no summary.json written here


def test_load_results_reads_tracking_tune_and_calibrate_folders(tmp_path):
    for command, name, text in (
        ("tracking", "tracking_errors.csv", "sensor,rollout,sample,error_mm,detected\netoh,0,0,12.5,1\neinh,0,0,,0\n"),
        ("tune", "history.csv", "step,objective,goal.alpha\n0,-0.5,0.8\n1,-0.6,0.75\n"),
        ("calibrate", "family.csv", "latency_s,temporal_noise_m\n0.1,0.025\n"),
    ):
        d = tmp_path / command
        d.mkdir()
        _files.mark_folder(d, command)
        (d / name).write_text(text)
        _files.write_summary(d / "summary.json", {"experiment": command})
        df = hvs_jax.load_results(d)
        assert df.attrs["command"] == command and df.attrs["summary"]["experiment"] == command
        assert "provenance" in df.attrs["summary"]
    assert np.isnan(hvs_jax.load_results(tmp_path / "tracking")["error_mm"].iloc[1])
    assert list(hvs_jax.load_results(tmp_path / "tune")["goal.alpha"]) == [0.8, 0.75]


def test_load_results_refuses_what_holds_no_rows(tmp_path):
    with pytest.raises(ConfigError, match="not an hvs output folder"):
        hvs_jax.load_results(tmp_path)
    _files.mark_folder(tmp_path, "bench")
    with pytest.raises(ConfigError, match="hvs bench, which writes no per-row results"):
        hvs_jax.load_results(tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    _files.mark_folder(run, "run")
    with pytest.raises(ConfigError, match="did not finish"):
        hvs_jax.load_results(run)


@pytest.fixture
def fake(monkeypatch):
    monkeypatch.setattr(loop, "run_batch", fake_run_batch)


def test_a_sweep_loads_with_its_parameters_as_columns(fake, sweep_spec_path, tmp_path):
    out = tmp_path / "sweep"
    assert cli.main(["sweep", str(sweep_spec_path), "--out", str(out), "--quiet"]) == 0
    df = hvs_jax.load_results(out)
    assert len(df) == 48 and {"goal.alpha", "master.hysteresis_m", "success", "time_to_goal_s"} <= set(df.columns)
    assert df["time_to_goal_s"].isna().sum() == (~df["success"]).sum()  # blank exactly where it failed
    summary = df.attrs["summary"]
    assert summary["provenance"]["argv"][:2] == ["hvs", "sweep"] and "config" in summary


def test_the_readme_snippet_plots_a_sweep(fake, sweep_spec_path, tmp_path, monkeypatch, capsys):
    import matplotlib

    matplotlib.use("Agg")
    section = README.read_text().split("## Loading results", 1)[1].split("\n## ", 1)[0]
    (snippet,) = re.findall(r"```python\n(.*?)```", section, re.S)
    monkeypatch.chdir(tmp_path)
    assert cli.main(["sweep", str(sweep_spec_path), "--out", "runs/alpha_hysteresis", "--quiet"]) == 0
    capsys.readouterr()
    (tmp_path / "snippet.py").write_text(snippet)
    runpy.run_path(str(tmp_path / "snippet.py"), run_name="__main__")
    printed = capsys.readouterr().out.split()
    assert printed[0] == "goal.alpha" and printed[1:] == ["0.6", "0.62", "0.9", "0.62"]  # the fake: 10 of 16 a chunk
    assert (tmp_path / "success_vs_alpha.png").stat().st_size > 1000


def test_table_rows_of_a_touch_have_no_accuracy():
    from hvs_jax.experiments import table1

    m = metrics_of([True, True], accuracy_m=[0.035, 0.036])
    m = {k: np.repeat(v, 2, axis=0) for k, v in m.items()}  # both modes
    touch = table1.rows_for("ball", m, criterion="touch")
    assert [r["accuracy_mm"] for r in touch] == [None, None] and touch[0]["accuracy_mm_ci95_lo"] is None
    aim = table1.rows_for("bullseye", m, criterion="aim")
    assert aim[0]["accuracy_mm"] == pytest.approx(35.5)
