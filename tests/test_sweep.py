"""Sweeps: a 2 x 2 grid equals four single runs; a killed sweep resumes with nothing lost or repeated."""

import csv
import dataclasses

import numpy as np
import pytest

from hvs_jax import config as C
from hvs_jax import loop, sweep
from hvs_jax.config import ConfigError
from hvs_jax.experiments import servo


def _rows(path):
    with open(path) as f:
        return sorted(
            (r["setting"], r["case"], r["success"], r["time_to_goal_s"], r["accuracy_mm"]) for r in csv.DictReader(f)
        )


@pytest.mark.e2e
def test_killed_sweep_resumes(sweep_spec_path, sweep_one_shot, tmp_path):
    spec = sweep.load_spec(sweep_spec_path)
    sweep.run(spec, tmp_path, max_chunks=1)  # "killed" after its first chunk
    with open(tmp_path / "results.csv") as f:
        assert len(list(csv.DictReader(f))) == spec.chunk
    summary = sweep.run(spec, tmp_path)
    with open(tmp_path / "results.csv") as f:
        chunks = [r["chunk"] for r in csv.DictReader(f)]
    assert len(chunks) == 4 * 12  # 4 settings x 12 bulls-eye cases, each once
    assert _rows(tmp_path / "results.csv") == _rows(sweep_one_shot[0] / "results.csv")
    assert summary["complete"] and summary == sweep_one_shot[1]


@pytest.mark.e2e
def test_grid_equals_single_runs(sweep_spec_path, sweep_one_shot):
    spec = sweep.load_spec(sweep_spec_path)
    rows = _rows(sweep_one_shot[0] / "results.csv")
    exp = servo.build("bullseye", spec.base, seed=0)
    for si, setting in enumerate(spec.settings):
        p = loop.with_mode(loop.default_params(C.replace(spec.base, setting)), "hybrid")
        # the sweep's chunk size: the sweep's compiled function (the same task), run on one setting
        m = loop.run_batch(exp.task, *loop.cross([p], exp.scenarios), pad_to=spec.chunk)
        mine = [r for r in rows if r[0] == str(si)]
        mine.sort(key=lambda r: int(r[1]))
        ok = m["success"]
        np.testing.assert_array_equal([int(r[2]) for r in mine], ok.astype(int))
        np.testing.assert_allclose([float(r[3]) for r, o in zip(mine, ok) if o], m["time_to_goal_s"][ok], atol=1e-3)
        # time to goal and accuracy exist only for a successful action: blank otherwise, never a placeholder
        assert all((r[3] == "") == (not o) and (r[4] == "") == (not o) for r, o in zip(mine, ok))


@pytest.mark.e2e
def test_summary_names_the_best(sweep_one_shot):
    _, s = sweep_one_shot
    e = s["experiments"]["bullseye"]
    assert e["metric"] == "accuracy_mm" and len(e["settings"]) == 4
    vals = [p["accuracy_mm"] for p in e["settings"] if p["accuracy_mm"] is not None]
    assert e["best"]["accuracy_mm"] == min(vals)


def _row(setting, success, time_s):
    return {
        "experiment": "ball",
        "setting": setting,
        "success": int(success),
        "failed": 0,
        "time_to_goal_s": time_s if success else None,
        "accuracy_mm": 30.0 if success else None,
    }


def test_a_success_tie_is_broken_by_the_shorter_time_to_goal(tmp_path):
    """Two settings touch every time; the one with the shorter median time to goal is best
    (before, the first setting was named on any tie)."""
    (tmp_path / "s.toml").write_text('[sweep]\nexperiments = ["ball"]\n[grid]\n"goal.alpha" = [0.5, 1.0]\n')
    spec = sweep.load_spec(tmp_path / "s.toml")
    rows = [_row(0, True, t) for t in (9.0, 10.0, 11.0)] + [_row(1, True, t) for t in (7.0, 8.0, 8.5)]
    best = sweep.summarise(spec, rows)["experiments"]["ball"]["best"]
    assert best["setting"] == 1 and best["time_to_goal_s"] == 8.0
    rows[-1] = _row(1, False, None)  # one failure: success decides first
    best = sweep.summarise(spec, rows)["experiments"]["ball"]["best"]
    assert best["setting"] == 0 and best["success_rate"] == 1.0


@pytest.mark.parametrize(
    "text, fragment",
    [
        ('[sweep]\nexperiments = ["juggle"]\n', "unknown experiment"),
        ("[sweep]\nbogus = 1\n", "unknown key 'sweep.bogus'"),
        ('[grid]\n"goal.alpha" = [2.0]\n', "out of range"),
        ('[grid]\n"goal.alfa" = [0.5]\n', "unknown config key"),
        ('[grid]\n"goal.alpha" = [0.5]\n[random]\n"goal.alpha" = [0.5, 1.0]\n', "not both"),
        ('[[cases]]\n"goal.alpha" = 0.5\n[grid]\n"goal.alpha" = [0.5]\n', "also in the grid section"),
        ('[[cases]]\n"goal.alpha" = [0.5, 0.6]\n', "must be one value"),
        ('[[cases]]\n"goal.alpha" = 0.5\n[[cases]]\n"goal.alpha" = 0.50\n', "the same setting"),
        ('[[cases]]\n"goal.alfa" = 0.5\n', "unknown config key"),
        ('[[cases]]\n"master.mode" = "hybrid"\n', "cannot vary within a sweep"),
        ("[[cases]]\n", "sets no key"),
        ("cases = 3\n", "array of tables"),
    ],
)
def test_bad_sweep_files(tmp_path, text, fragment):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=fragment):
        sweep.load_spec(p)


def test_cases_cross_the_grid_each_with_every_key_any_case_sets(tmp_path):
    """[[cases]] x [grid], case-major: a key one case leaves out takes the base config's value, so
    every setting names the same keys (the controllers of sweeps/moving_*.toml)."""
    p = tmp_path / "cases.toml"
    p.write_text(
        "[sweep]\nchunk = 22\n"
        '[[cases]]\n"planner.planning" = "stop_and_go"\n'
        '[[cases]]\n"planner.planning" = "velocity"\n"planner.velocity_gain_1_s" = 16\n'
        '[grid]\n"experiment.target_speed_m_s" = [0.0, 0.2]\n'
    )
    spec = sweep.load_spec(p, sets=["planner.velocity_gain_1_s=8"])
    assert list(spec.settings) == [
        {"planner.planning": p, "planner.velocity_gain_1_s": k, "experiment.target_speed_m_s": v}
        for p, k in (("stop_and_go", 8.0), ("velocity", 16.0))  # the base's (with --set), and the case's
        for v in (0.0, 0.2)
    ]
    plan = sweep._rows_plan(spec)  # planning and the speed are static: a group per setting, in order
    assert [rows for rows in plan.values()] == [[(si, "hybrid", 0)] for si in range(4)]


def _summary_by_filter(spec, rows):
    """The summary computed the slow, obvious way: each setting's rows filtered from all rows."""
    out = {}
    for exp in spec.experiments:
        metric = sweep.METRIC_OF[exp]
        per = {}
        for si in range(len(spec.settings)):
            sel = [r for r in rows if r["experiment"] == exp and int(r["setting"]) == si]
            if not sel:
                continue
            ok = [bool(int(r["success"])) and not int(r["failed"]) for r in sel]
            if metric == "success_rate":
                val = sum(ok) / len(ok)
            else:
                acc = [float(r["accuracy_mm"]) for r, o in zip(sel, ok) if o]
                val = float(np.median(acc)) if acc else None
            per[si] = (val, len(sel))
        out[exp] = per
    return out


def test_the_summary_groups_rows_as_a_filter_per_setting_would():
    """sweep.summarise groups the rows once (O(rows)); its values equal a per-setting filter's,
    with settings missing from the rows, failures, and the bulls-eye's accuracy metric."""
    from benchmarks import sweep_summary

    spec, rows = sweep_summary.synthetic(40, 7, seed=3)
    spec = dataclasses.replace(spec, experiments=("ball", "bullseye"))
    rng = np.random.default_rng(4)
    more = [dict(r, experiment="bullseye", failed=int(rng.random() < 0.1)) for r in rows]
    rows = [r for r in rows + more if int(r["setting"]) % 9 != 4]  # some settings have no rows
    rng.shuffle(rows)
    got = sweep.summarise(spec, rows)
    want = _summary_by_filter(spec, rows)
    assert got["complete"] is False
    for exp in spec.experiments:
        metric = sweep.METRIC_OF[exp]
        per = got["experiments"][exp]["settings"]
        assert {p["setting"]: (p[metric], p["rollouts"]) for p in per} == want[exp]
