"""hvs tune --estimator optuna: ask/tell in generations of one hard batch, the study's storage
in the out folder (resume without recomputing), determinism, the summary; the loop is faked
(a stand-in for `loop.run_batch` whose metrics are a function of each row's alpha only)."""

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("optuna")

import hvs_jax  # noqa: E402
from hvs_jax import cli, loop, tune, tune_optuna  # noqa: E402

DATA = Path(__file__).parent / "data"
N_TRAIN = 4  # tests/data/tune_small.toml: cases [0, 5, 10, 15] of seed 0
N_HELD = 8  # its held-out seeds 1, 2
CHUNK = 16  # its tune.chunk: 4 trials of 4 rollouts per generation


class _Fake:
    """loop.run_batch of the same contract: success where alpha > 0.4, time to goal smallest at
    alpha = 0.6; records each call's rows."""

    def __init__(self, interrupt_at=None):
        self.rows, self.interrupt_at = [], interrupt_at

    def __call__(self, task, ps, scs, pad_to=None):
        if len(self.rows) == self.interrupt_at:
            raise KeyboardInterrupt
        a = np.asarray(ps.values.goal.alpha, float)
        self.rows.append(a.size)
        return {
            "success": a > 0.4,
            "failed": np.zeros(a.size, bool),
            "time_to_goal_s": 2.0 + 10.0 * (a - 0.6) ** 2,
        }


def _tune_file(tmp_path, trials, extra=""):
    p = tmp_path / f"t{trials}{len(extra)}.toml"
    text = (DATA / "tune_small.toml").read_text()
    text = text.replace('config = "alpha_0.3.toml"', f'config = "{DATA / "alpha_0.3.toml"}"\ntrials = {trials}{extra}')
    p.write_text(text)
    return p


def _run(monkeypatch, fake, path, out) -> int:
    monkeypatch.setattr(loop, "run_batch", fake)
    return cli.main(["tune", str(path), "--out", str(out), "--estimator", "optuna"])


def _history(out):
    with open(out / "history.csv") as f:
        return list(csv.DictReader(f))


def test_one_hard_batch_per_generation(tmp_path, monkeypatch):
    """10 trials of 4 rollouts at 4 trials a generation: 3 generations, one run_batch each (the
    last one padded), then the held-out check's one; trial 0 is the defaults."""
    fake = _Fake()
    assert _run(monkeypatch, fake, _tune_file(tmp_path, 10), tmp_path / "o") == 0
    assert fake.rows == [CHUNK, CHUNK, 2 * N_TRAIN, 2 * N_HELD]
    h = _history(tmp_path / "o")
    assert [int(r["trial"]) for r in h] == list(range(10))
    assert [int(r["generation"]) for r in h] == [0] * 4 + [1] * 4 + [2] * 2
    assert [int(r["rollouts"]) for r in h] == [N_TRAIN * (i + 1) for i in range(10)]
    assert float(h[0]["goal.alpha"]) == pytest.approx(0.3)


def test_summary(tmp_path, monkeypatch):
    out = tmp_path / "o"
    assert _run(monkeypatch, _Fake(), _tune_file(tmp_path, 10), out) == 0
    s = json.loads((out / "summary.json").read_text())
    h = _history(out)
    best = min(h, key=lambda r: float(r["objective"]))
    assert s["estimator"] == "optuna" and s["gradient_check"] is None and s["tuned_step"] is None
    assert s["tuned"] == {"goal.alpha": float(best["goal.alpha"])}
    assert s["rollouts"] == {"tuning": 10 * N_TRAIN, "grid": 0}
    assert s["objective"]["start"] == pytest.approx(float(h[0]["objective"]))
    assert s["objective"]["tuned"] == pytest.approx(float(best["objective"]))
    o = s["optuna"]
    assert (o["sampler"], o["storage"], o["study"]) == ("tpe", "optuna.sqlite", tune_optuna.STUDY_NAME)
    assert (o["trials"], o["trials_per_batch"], o["best_trial"]) == (10, 4, int(best["trial"]))
    assert (o["resumed_trials"], o["evaluated_trials"], o["hard_batches"]) == (0, 10, 3)
    held = {r["setting"]: r for r in s["held_out"]}
    assert set(held) == {"tuned", "defaults"} and held["defaults"]["success_rate"] == 0.0  # alpha 0.3
    assert held["tuned"]["rollouts"] == N_HELD and held["tuned"]["ci95_lo"] <= held["tuned"]["success_rate"]
    assert float(best["goal.alpha"]) > 0.4  # TPE found the fake's successful side
    df = hvs_jax.load_results(out)  # one row per trial
    assert list(df["trial"]) == list(range(10)) and df.attrs["summary"]["estimator"] == "optuna"


def test_same_seed_same_trials_and_a_rerun_recomputes_nothing(tmp_path, monkeypatch):
    path = _tune_file(tmp_path, 10)
    assert _run(monkeypatch, _Fake(), path, tmp_path / "a") == 0
    assert _run(monkeypatch, _Fake(), path, tmp_path / "b") == 0
    assert _history(tmp_path / "a") == _history(tmp_path / "b")
    again = _Fake()
    assert _run(monkeypatch, again, path, tmp_path / "a") == 0
    assert again.rows == [2 * N_HELD]  # the held-out check only
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert (s["optuna"]["resumed_trials"], s["optuna"]["evaluated_trials"]) == (10, 0)
    assert _history(tmp_path / "a") == _history(tmp_path / "b")
    other = _tune_file(tmp_path, 10, "\nsample_seed = 1")
    assert _run(monkeypatch, _Fake(), other, tmp_path / "c") == 0
    assert _history(tmp_path / "c") != _history(tmp_path / "a")


def test_an_interrupted_generation_resumes_as_if_uninterrupted(tmp_path, monkeypatch):
    """Killed in generation 1 (its 4 trials asked, not told): the rerun scores those 4 with the
    parameters they were given and asks the rest; the trials are those of an uninterrupted run.
    A larger budget continues the study from where it stands."""
    path = _tune_file(tmp_path, 10)
    assert _run(monkeypatch, _Fake(), path, tmp_path / "whole") == 0
    assert _run(monkeypatch, _Fake(interrupt_at=1), path, tmp_path / "cut") == 130
    assert not (tmp_path / "cut" / "history.csv").exists()
    rerun = _Fake()
    assert _run(monkeypatch, rerun, path, tmp_path / "cut") == 0
    assert rerun.rows == [CHUNK, 2 * N_TRAIN, 2 * N_HELD]
    assert _history(tmp_path / "cut") == _history(tmp_path / "whole")
    more = _Fake()
    assert _run(monkeypatch, more, _tune_file(tmp_path, 14), tmp_path / "cut") == 0
    assert more.rows == [CHUNK, 2 * N_HELD]
    h = _history(tmp_path / "cut")
    assert len(h) == 14 and h[:10] == _history(tmp_path / "whole")


def test_another_spec_in_the_folder_is_one_line(tmp_path, monkeypatch, capsys):
    assert _run(monkeypatch, _Fake(), _tune_file(tmp_path, 4), tmp_path / "o") == 0
    capsys.readouterr()
    assert _run(monkeypatch, _Fake(), _tune_file(tmp_path, 4, "\ntime_weight = 0.2"), tmp_path / "o") == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("hvs:")]  # past progress lines
    assert len(err) == 1 and "another tune spec" in err[0] and "time_weight: stored 0.5, now 0.2" in err[0]


def test_a_missing_optuna_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "optuna", None)  # import optuna raises ImportError
    assert cli.main(["tune", str(_tune_file(tmp_path, 4)), "--out", str(tmp_path / "o"), "--estimator", "optuna"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs the optuna package" in err[0] and "hvs_jax[optuna]" in err[0]
    assert not (tmp_path / "o").exists()


def test_the_spec_reads_the_budget():
    spec = tune.load_spec(Path(__file__).parents[1] / "sweeps" / "tune_alpha_hysteresis.toml", estimator="optuna")
    assert (spec.estimator, spec.trials, spec.trials_per_batch) == ("optuna", 32, None)
