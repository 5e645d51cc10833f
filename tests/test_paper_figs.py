"""paper_figs/: every figure script writes a PNG from tiny inputs in the documented formats.

The inputs are synthetic files written here (table1, tracking, sweep, tune outputs), except
the timeline (one real traced rollout of 1.5 s) and the workcell (the real model).
"""

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest

import hvs_jax  # noqa: F401  (must precede any jax import)

FIGS = Path(__file__).resolve().parents[1] / "paper_figs"
sys.path.insert(0, str(FIGS))

import _common  # noqa: E402
import estimators as estimators_fig  # noqa: E402
import heatmap  # noqa: E402
import make_all  # noqa: E402
import moving  # noqa: E402
import table1  # noqa: E402
import table1_band  # noqa: E402
import timeline  # noqa: E402
import tracking  # noqa: E402
import tuning  # noqa: E402
import workcell as workcell_fig  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
MIN_PNG_BYTES = 20_000  # a titled, labelled figure is far above this; an empty canvas is below


def assert_png(path: Path) -> None:
    data = Path(path).read_bytes()
    assert data[:8] == PNG_MAGIC, path
    assert len(data) > MIN_PNG_BYTES, (path, len(data))


@pytest.fixture(autouse=True)
def no_hvs_runs(monkeypatch):
    """A figure test must not start a real hvs run: its inputs are written by the test."""

    def refuse(args):
        raise AssertionError(f"unexpected hvs run: {args}")

    monkeypatch.setattr(_common, "hvs", refuse)


def write_table1(runs: Path) -> None:
    rows = []
    for sc, paper in (("ball", (0.95, 0.68)), ("bullseye", (None, None)), ("hand", (0.75, 0.58))):
        for mode, p in zip(("hybrid", "kinect_only"), paper):
            rows.append(
                {
                    "scenario": sc,
                    "mode": mode,
                    "rollouts": 4,
                    "success_rate": 0.75,
                    "success_ci95_lo": 0.3,
                    "success_ci95_hi": 0.95,
                    "time_to_goal_s": 5.0,
                    "iterations": 4.0,
                    "accuracy_mm": 20.0 if sc == "bullseye" else None,
                    "paper_success_rate": p,
                    "paper_time_to_goal_s": 9.0 if sc == "ball" else None,
                    "paper_iterations": None,
                    "paper_accuracy_mm": 15.0 if sc == "bullseye" and mode == "hybrid" else None,
                }
            )
    (runs / "table1").mkdir(parents=True)
    (runs / "table1" / "summary.json").write_text(json.dumps({"rows": rows, "seed": 0}))


def write_tracking(runs: Path) -> None:
    d = runs / "tracking"
    d.mkdir(parents=True)
    rng = np.random.default_rng(0)
    with open(d / "tracking_errors.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["sensor", "rollout", "sample", "error_mm", "detected"])
        for sensor, scale in (("etoh", 38.0), ("einh", 18.0)):
            for i in range(200):
                ok = i % 17 != 0
                w.writerow([sensor, i // 20, i % 20, f"{rng.gamma(4.0, scale / 4):.3f}" if ok else "", int(ok)])
    (d / "summary.json").write_text(
        json.dumps({"paper_etoh_median_mm": 38.0, "paper_einh_median_mm": 18.0, "rollouts": 10, "seed": 0})
    )


def write_sweep(runs: Path) -> None:
    from hvs_jax import sweep

    d = runs / "sweep_alpha_hysteresis"
    d.mkdir(parents=True)
    settings, per = [], []
    for a in (0.6, 0.8, 1.0):
        for h in (0.0, 0.05):
            st = {"goal.alpha": a, "master.hysteresis_m": h}
            v = 0.9 - h * 4 + (a - 0.8) * 0.1
            per.append(
                {"setting": len(settings), "params": st, "success_rate": v, "ci95": [v - 0.1, v + 0.05], "rollouts": 6}
            )
            settings.append(st)
    summary = {
        "experiments": {"ball": {"metric": "success_rate", "settings": per, "best": per[4]}},
        "settings": settings,
        "complete": True,
    }
    (d / "summary.json").write_text(json.dumps(summary))
    with open(d / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(sweep.COLUMNS + ["goal.alpha", "master.hysteresis_m"])
        w.writerow(["ball|-|0", "ball", 0, "hybrid", 0, 0, 1, 0, "3.0", 3, "20.0", "0.0", 10, 0, 0.6, 0.0])


def write_tune(runs: Path, grid_best=True, held_out=True) -> None:
    """history.csv and summary.json as the `hvs tune` contract gives them."""
    d = runs / "tune"
    d.mkdir(parents=True, exist_ok=True)
    keys = ["goal.alpha", "master.hysteresis_m"]
    with open(d / "history.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "objective"] + keys)
        for s in range(12):
            w.writerow([s, 0.4 * np.exp(-s / 4) + 0.1, 0.8 + 0.01 * s, 0.05 - 0.003 * s])
    summary = {
        "params": keys,
        "tuned": {"goal.alpha": 0.91, "master.hysteresis_m": 0.017},
        "defaults": {"goal.alpha": 0.8, "master.hysteresis_m": 0.05},
        "grid_best": {"goal.alpha": 1.0, "master.hysteresis_m": 0.0, "objective": 0.12} if grid_best else None,
        "held_out": [
            {"setting": s, "success_rate": v, "ci95_lo": v - 0.1, "ci95_hi": min(1.0, v + 0.06), "rollouts": 44}
            for s, v in (("tuned", 0.9), ("defaults", 0.8), ("grid_best", 0.93))
        ]
        if held_out
        else [],
    }
    (d / "summary.json").write_text(json.dumps(summary))


def test_table1(tmp_path):
    write_table1(tmp_path / "runs")
    assert_png(table1.main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]))


def test_table1_band(tmp_path):
    """The band figure from a small fake `hvs table1 --band` output: three members, two scenarios."""
    band = []
    for sc in ("ball", "bullseye"):
        for mode in ("hybrid", "kinect_only"):
            for metric, vals, paper in (
                ("success_rate", [0.9, 0.8, 0.6], 0.95),
                ("time_to_goal_s", [6.0, 7.5, 9.0], None),
                ("iterations", [3.0, 4.0, 4.0], 5.0),
                ("accuracy_mm", [None, 12.0, 20.0], 15.0),
            ):
                known = [v for v in vals if v is not None]
                band.append(
                    {
                        "scenario": sc,
                        "mode": mode,
                        "metric": metric,
                        "band_lo": min(known),
                        "band_hi": max(known),
                        "default": vals[1],
                        "ci95_lo": vals[1] * 0.8,
                        "ci95_hi": vals[1] * 1.1,
                        "paper": paper,
                        "member_values": vals,
                    }
                )
    d = tmp_path / "runs" / "table1_band"
    d.mkdir(parents=True)
    members = [{"latency_s": x} for x in (0.1, 0.2, 0.3)]
    (d / "summary.json").write_text(json.dumps({"band": band, "members": members, "seed": 0}))
    assert_png(table1_band.main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]))


def test_tracking(tmp_path):
    write_tracking(tmp_path / "runs")
    errors = tracking.read_errors(tmp_path / "runs" / "tracking" / "tracking_errors.csv")
    assert errors["etoh"][0].size == 200 - 12 and errors["einh"][1] == pytest.approx(188 / 200)
    assert_png(tracking.main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]))


def test_heatmap(tmp_path):
    write_sweep(tmp_path / "runs")
    summary = json.loads((tmp_path / "runs" / "sweep_alpha_hysteresis" / "summary.json").read_text())
    name, metric, keys, _, _, val, *_ = heatmap.grid(summary)
    assert (name, metric, keys) == ("ball", "success_rate", ["goal.alpha", "master.hysteresis_m"])
    assert val.shape == (3, 2) and val[1, 1] == pytest.approx(0.7)  # alpha 0.8, 5 cm
    assert_png(heatmap.main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]))


def write_moving_sweeps(runs: Path) -> None:
    """results.csv of the three moving sweeps, as hvs sweep writes them: 2 speeds x 4 controllers x 4 rollouts
    (the hand's with the law's release rule among the keys)."""
    cases = [  # planning, prediction, lead, converged
        ("stop_and_go", "off", 0.0, "still"),
        ("velocity", "off", 0.0, "still"),
        ("velocity", "constant_velocity", 0.0, "tracking"),
        ("velocity", "constant_velocity", 0.2, "tracking"),
    ]
    for name in moving.BENCHMARKS:
        d = runs / f"sweep_{name}"
        d.mkdir(parents=True)
        keys = ["planner.planning", "master.prediction", "planner.velocity_lead_s"]
        keys += ["planner.velocity_converged"] * (name == "moving_hand") + ["experiment.target_speed_m_s"]
        with open(d / "results.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(
                ["chunk", "experiment", "setting", "mode", "seed", "case", "success", "failed", "time_to_goal_s"] + keys
            )
            for si, (plan, pred, lead, conv) in enumerate(cases):
                for speed in (0.0, 0.2):
                    for case in range(4):
                        ok = case < 1 + si  # controller i succeeds in i + 1 of 4
                        t = f"{2.0 + case:.3f}" if ok else ""
                        extra = [conv] * (name == "moving_hand")
                        w.writerow(["c", name, si, "hybrid", 0, case, int(ok), 0, t, plan, pred, lead, *extra, speed])


def test_moving(tmp_path):
    write_moving_sweeps(tmp_path / "runs")
    tab = moving.table(tmp_path / "runs" / "sweep_moving_hand" / "results.csv")
    assert set(tab) == {"stop_and_go", "velocity_still", "velocity_predicted", "moving_fast"}
    assert tab["moving_fast"][0.2] == (4, 4, 3.5) and tab["stop_and_go"][0.0] == (1, 4, 2.0)
    assert tab["velocity_predicted"][0.2] == (3, 4, 3.0)  # 3 of 4, median of 2, 3, 4 s
    ball = moving.table(tmp_path / "runs" / "sweep_moving_ball" / "results.csv")
    assert "velocity" in ball and "velocity_still" not in ball  # no release rule among the keys: the law
    assert_png(moving.main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]))


@pytest.mark.parametrize("grid_best,held_out", [(True, True), (False, False)])
def test_tuning(tmp_path, grid_best, held_out):
    write_tune(tmp_path / "runs", grid_best, held_out)
    assert_png(tuning.main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]))


def write_estimators(runs: Path) -> None:
    """estimators.json of both studies as benchmarks/estimators.py writes it (the keys the figure reads)."""
    for name in estimators_fig.STUDIES:
        write_study(runs / "estimators" / name)


def write_study(d: Path) -> None:
    """One study's estimators.json in folder d."""
    d.mkdir(parents=True)
    budgets = [
        {
            "budget": b,
            **{
                e: {"bias": bias, "std": 2.0 / np.sqrt(b)}
                for e, bias in (("pathwise", 0.3), ("smoothed", 0.02), ("blend", 0.05))
            },
        }
        for b in (44, 88, 176, 352)
    ]
    curve = lambda c: [{"rollouts": c * (s + 1), "objective": -0.7 - 0.01 * s} for s in range(8)]  # noqa: E731
    held = {
        s: {"success_rate": v, "ci95_lo": v - 0.07, "ci95_hi": min(1.0, v + 0.04), "rollouts": 88}
        for s, v in (
            ("pathwise", 0.93),
            ("smoothed", 0.95),
            ("blend", 0.94),
            ("defaults", 0.92),
            ("grid_best", 0.96),
        )
    }
    study = {
        "budgets": budgets,
        "reference": {"stderr": [0.1, 0.05], "rollouts": 1056},
        "tuning": {
            "curves": {"pathwise": curve(66), "smoothed": curve(132), "blend": curve(198)},
            "grid": {"rollouts": 4224, "best": {"hard_objective": -0.75}},
            "held_out": held,
        },
    }
    (d / "estimators.json").write_text(json.dumps(study))


def test_estimators(tmp_path, monkeypatch):
    monkeypatch.setattr(estimators_fig, "study_run", lambda args: pytest.fail(f"unexpected study run: {args}"))
    write_estimators(tmp_path / "runs")
    assert_png(estimators_fig.main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]))


def test_estimators_missing_input_runs_the_study(tmp_path, monkeypatch):
    """A missing estimators.json runs `python -m benchmarks.estimators TUNE --out DIR` (here faked), once."""
    calls = []

    def fake(args):
        args = [str(a) for a in args]
        calls.append(args)
        write_study(Path(args[args.index("--out") + 1]))

    monkeypatch.setattr(estimators_fig, "study_run", fake)
    runs = tmp_path / "runs"
    assert_png(estimators_fig.main(["--runs", str(runs), "--out", str(tmp_path / "out")]))
    want = [[str(f), "--out", str(runs / "estimators" / name)] for name, (_, f) in estimators_fig.STUDIES.items()]
    assert calls == want
    estimators_fig.main(["--runs", str(runs), "--out", str(tmp_path / "out")])
    assert len(calls) == 2  # present now: not run again


def test_missing_input_runs_the_hvs_command(tmp_path, monkeypatch):
    """A missing output runs its hvs command (here faked), and the command line parses."""
    from hvs_jax import cli

    calls = []

    def fake(args):
        args = [str(a) for a in args]
        calls.append(args)
        cli.build_parser().parse_args(args)  # a valid hvs command line
        write_tracking(Path(args[args.index("--out") + 1]).parent)

    monkeypatch.setattr(_common, "hvs", fake)
    assert_png(tracking.main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]))
    assert calls == [["tracking", "--out", str(tmp_path / "runs" / "tracking")]]
    tracking.main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")])
    assert len(calls) == 1  # present now: not run again


def test_make_all_reports_a_figure_it_cannot_make(tmp_path, capsys):
    write_table1(tmp_path / "runs")
    with pytest.raises(SystemExit) as e:  # no tune output, and hvs runs are refused here
        make_all.main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--only", "table1", "tuning"])
    assert e.value.code == 1
    assert_png(tmp_path / "out" / "table1.png")
    assert "failed: tuning" in capsys.readouterr().err


def synthetic_trace(planning="stop_and_go") -> dict:
    """8 ticks; estimates from tick 1; boundaries at ticks 1 and 5; plans at 1 (far), 2 (near, < 2 cm), 6."""
    n = 8
    s = np.tile([0.0, 0.3, 0.7], (n, 1)).astype(np.float32)
    y_goal = np.zeros((n, 3), np.float32) + [0.0, 0.0, 0.7]
    y_goal[1:5] = [0.0, 0.29, 0.7]  # plan at tick 1, started there: |s - y| = 0.3 m -> alpha 0.8
    y_goal[5:] = [0.0, 0.3, 0.7]  # plan at tick 2, started at 5: |s - y| = 0.01 m -> alpha 1
    tr = {k: np.zeros((n, 3), np.float32) for k in ("tip_m", "target_m", "etoh_m", "einh_m")}
    tr["tip_m"][:] = [0.0, 0.0, 0.7]
    tr.update(
        s_m=s,
        y_goal_m=y_goal,
        qpos=np.zeros((n, 6), np.float32),
        mode=np.array([0, 0, 0, 1, 1, 1, 0, 0]),
        distance_m=np.linspace(0.3, 0.0, n),
        boundary=np.isin(np.arange(n), [1, 5]),
        etoh_ok=np.arange(n) >= 1,
        einh_ok=np.isin(np.arange(n), [3, 4, 5]),
        tick_s=0.1,
        alpha=0.8,
        near_m=0.02,
        planning=planning,
        goal_tick=2,
        success=True,
        time_to_goal_s=0.6,
        label="waypoint 0",
        mode_name="hybrid",
        seed=0,
        success_tol_m=0.005,
    )
    return tr


def test_timeline_alpha_from_a_synthetic_trace(tmp_path):
    tr = synthetic_trace()
    # Both modes plan on the first estimate, then on the tick after each boundary (Fig. 3).
    plans, gap, alpha = timeline.alpha_in_use(tr)
    assert plans.tolist() == [1, 2, 6]
    assert gap == pytest.approx([0.3, 0.01, 0.0], abs=1e-6)
    assert np.isnan(alpha[0]) and (alpha[1:5] == 0.8).all() and (alpha[5:] == 1.0).all()
    assert timeline.plan_ticks(synthetic_trace("parallel")).tolist() == [1, 2, 6]
    path = timeline.cache_path(tmp_path / "runs", 0, "hybrid", 0, 0.8)
    path.parent.mkdir(parents=True)
    np.savez(path, **tr)
    out = timeline.main(
        ["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--waypoint", "0", "--horizon-s", "0.8"]
    )
    assert_png(out)


@pytest.mark.e2e
def test_timeline_real_rollout_follows_eq1(tmp_path):
    """A real 1.5 s traced rollout: the plot, and each plan's y* = y + alpha (s - y) with alpha rebuilt."""
    args = ["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out"), "--horizon-s", "1.5"]
    assert_png(timeline.main(args))
    path = timeline.cache_path(tmp_path / "runs", timeline.DEFAULT_WAYPOINT, "hybrid", 0, 1.5)
    tr = timeline.load_trace(path)
    assert set(timeline.TRACE_KEYS) <= set(tr) and len(tr["boundary"]) == 15
    plans, gap, _ = timeline.alpha_in_use(tr)
    # Each plan's y* becomes the running goal at the boundary that starts it (the first at
    # or after the plan tick: the plan waits while the segment before it runs, Fig. 3).
    bounds = np.flatnonzero(tr["boundary"])
    started = plans <= bounds[-1]
    starts = bounds[np.searchsorted(bounds, plans[started])]
    assert started.sum() >= 1
    y_prev = np.concatenate([tr["tip_m"][:1], tr["y_goal_m"][:-1]])[plans][started]
    a = np.where(gap < tr["near_m"], 1.0, tr["alpha"])[started][:, None]
    s_plan = tr["s_m"][plans][started]
    # Eq. 1 (Sec. 2.3), unclipped inside the workspace box; float32 sums: 1e-5 m
    np.testing.assert_allclose(tr["y_goal_m"][starts], y_prev + a * (s_plan - y_prev), atol=1e-5)
    mtime = path.stat().st_mtime_ns
    timeline.main(args)  # cached: plotted again without simulating
    assert path.stat().st_mtime_ns == mtime


def test_workcell_geometry():
    cam = workcell_fig.frustum(np.zeros(3), np.eye(3), 90.0, 90.0, 1.0, 2.0)  # looks along -z
    np.testing.assert_allclose(cam["far"][:, 2], -2.0)
    np.testing.assert_allclose(np.abs(cam["far"][:, :2]), 2.0)  # tan(45 deg) = 1
    poly = workcell_fig.footprint(cam, -1.5)
    np.testing.assert_allclose(np.abs(poly), 1.5, atol=1e-9)
    assert len(poly) == 4 and workcell_fig.footprint(cam, 1.0) is None
    assert len(workcell_fig.box_edges(np.array([[0, 0, 0], [1, 2, 3.0]]))) == 12


@pytest.mark.parametrize("backend", ["matplotlib", "auto"])
def test_workcell(tmp_path, backend):
    """auto: the MuJoCo offscreen render where headless OpenGL works, else the matplotlib fallback."""
    assert_png(workcell_fig.main(["--out", str(tmp_path), "--backend", backend]))


def test_timeline_title_tells_first_touch_from_convergence():
    d = np.array([0.0, 0.3, 0.01, 0.004, 0.0, 0.0])  # at the tip before the ball arrives at tick 1: not counted
    tr = {"distance_m": d, "success_tol_m": 0.005, "tick_s": 0.5, "goal_tick": 1}
    assert timeline.verdict_of({**tr, "success": True, "time_to_goal_s": 2.5}) == (
        "first within 5 mm at 1.5 s, converged (time to goal) at 2.5 s"
    )
    assert timeline.verdict_of({**tr, "success": False, "time_to_goal_s": 3.0}) == (
        "no success (first within 5 mm at 1.5 s)"
    )
    far = {**tr, "distance_m": np.full(6, 0.2), "success": False, "time_to_goal_s": 3.0}
    assert timeline.verdict_of(far) == "no success"
