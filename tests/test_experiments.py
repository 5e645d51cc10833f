"""Experiment configs, the protocol builders, Table 1 rows, and `hvs run` end to end."""

import json
from pathlib import Path

import numpy as np
import pytest

import hvs_jax
from hvs_jax import cli, stats, workcell
from hvs_jax import config as C
from hvs_jax.experiments import common, drifting_head, servo, table1
from hvs_jax.experiments import hand as hand_lib
from hvs_jax.experiments import straw as straw_lib

ROOT = Path(__file__).resolve().parents[1]


def test_22_waypoints_on_the_box():
    pts = servo.ball_waypoints(centre_m=(0.0, 0.0, 0.0), size_m=(1.0, 0.5, 0.5))
    assert pts.shape == (22, 3) and len({tuple(p) for p in np.round(pts, 6)}) == 22
    # all on the surface of the 100 x 50 (deep, y) x 50 (high, z) cm box
    on_face = np.isclose(np.abs(pts), [0.5, 0.25, 0.25]).any(axis=1)
    assert on_face.all()
    corners = np.isclose(np.abs(pts), [0.5, 0.25, 0.25]).all(axis=1)
    assert corners.sum() == 8


def test_moving_path_speed_and_arrival():
    p = servo.moving_path([0, 0, 0], [0.5, 0, 0], 100, 0.1, speed_m_s=0.1, hold_ticks=5)
    assert np.allclose(p[:6], 0.0) and np.allclose(p[-1], [0.5, 0, 0])
    assert servo.arrival_tick(p) == 5 + 50
    assert np.diff(p[:, 0]).max() == pytest.approx(0.01, abs=1e-6)


def test_the_goal_tick_is_the_first_from_which_the_target_stays_where_it_ends():
    # Hand-made paths (ticks down the rows): the first tick from which every position is the last.
    a, b = [0.0, 0.0, 0.0], [0.1, 0.0, 0.0]
    assert servo.arrival_tick(np.array([a, b, b, b])) == 1  # moves on tick 1 and stays
    assert servo.arrival_tick(np.array([b, a, b, b, b])) == 2  # passes its end before it arrives
    assert servo.arrival_tick(np.array([a, a, b])) == 2  # arrives on the last tick
    assert servo.arrival_tick(np.array([b, b, b])) == 0  # never moves: from the start
    # Within the 1 um still tolerance: at rest; beyond it: moving.
    assert servo.arrival_tick(np.array([a, [5e-7, 0.0, 0.0], a])) == 0
    assert servo.arrival_tick(np.array([a, [2e-6, 0.0, 0.0], a])) == 2


def test_smooth_path_keeps_its_speed_and_box():
    rng = np.random.default_rng(0)
    lo, hi = np.array([-0.5, -0.4, 0.45]), np.array([0.5, 0.1, 0.95])
    for speed in (0.1, 0.3):
        p = servo.smooth_path(rng, [0.0, -0.15, 0.7], 150, 0.1, speed, lo, hi)
        assert p.shape == (150, 3) and np.allclose(p[0], [0.0, -0.15, 0.7])
        assert (p >= lo - 1e-6).all() and (p <= hi + 1e-6).all()
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
        moving = step > 1e-6
        # constant speed along the spline: a chord is at most the arc, and close to it on a smooth curve
        assert step.max() <= speed * 0.1 * (1 + 1e-4)
        assert np.median(step[moving]) > 0.97 * speed * 0.1
    still = servo.smooth_path(rng, [0.1, 0.0, 0.6], 20, 0.1, 0.0, lo, hi)
    assert np.allclose(still, [0.1, 0.0, 0.6])


def test_moving_starts_away_from_the_tip():
    cfg = C.load(ROOT / "configs" / "moving.toml")
    exp = servo.build("moving", cfg)
    tips = servo.ball_waypoints()
    gap = np.linalg.norm(np.asarray(exp.scenarios.target_pos_m)[:, 0] - tips, axis=1)
    assert (gap >= servo.MOVING_START_GAP_M).all()
    assert exp.task.action_end == "contact" and (np.asarray(exp.scenarios.goal_tick) == 0).all()


def test_a_tour_through_points_never_pauses_and_passes_each_in_order():
    pts = np.array([[0.0, 0.0, 0.5], [0.3, 0.0, 0.5], [0.3, 0.3, 0.5], [0.0, 0.3, 0.6]], np.float32)
    speed, tick_s, n = 0.1, 0.1, 400  # 40 s at 10 cm/s: 4 m, more than three laps of the ~1.3 m tour
    path = common.through_points(pts, n, tick_s, speed)
    step = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert path.shape == (n, 3) and np.allclose(path[0], pts[0])
    assert step.max() <= speed * tick_s * (1 + 1e-4) and step.min() > 0.8 * speed * tick_s  # never pauses
    lap = path[:125]  # the first lap (~1.3 m at 1 cm a tick)
    near = [int(np.argmin(np.linalg.norm(lap - p, axis=1))) for p in pts]
    assert near == sorted(near) and max(np.linalg.norm(path[i] - p) for i, p in zip(near, pts)) < speed * tick_s
    np.testing.assert_allclose(common.through_points(pts, 5, tick_s, 0.0), np.tile(pts[0], (5, 1)))


def test_the_moving_hand_leaves_the_previous_location_and_never_stops():
    exp = servo.build("moving_hand", C.load(ROOT / "configs" / "moving_hand.toml"))
    paths = np.asarray(exp.scenarios.target_pos_m)
    locs = hand_lib.LOCATIONS_M
    np.testing.assert_allclose(paths[:, 0], np.roll(locs, 1, axis=0), atol=1e-6)  # action i from location i - 1
    speed = np.linalg.norm(np.diff(paths, axis=1), axis=2) / exp.task.wc.config.sim.tick_s
    assert speed.min() > 0.08 and speed.max() < 0.1 * (1 + 1e-4)  # the config's 10 cm/s, no pause
    passes = np.linalg.norm(paths - locs[:, None], axis=2).min(axis=1)
    assert passes.max() < 0.01  # each action's hand passes through its own location
    assert exp.task.criterion == "deliver" and (np.asarray(exp.scenarios.goal_tick) == 0).all()
    np.testing.assert_allclose(np.asarray(exp.scenarios.q0), np.asarray(servo.build("hand").scenarios.q0))


def test_the_drifting_head_stays_within_its_sway_of_each_placement():
    exp = servo.build("drifting_head", C.load(ROOT / "configs" / "drifting_head.toml"))
    paths = np.asarray(exp.scenarios.target_pos_m)
    rest = np.repeat(straw_lib.FACES_M, len(straw_lib.STARTS_M), axis=0)
    np.testing.assert_allclose(paths[:, 0], rest)
    assert (np.abs(paths - rest[:, None]) <= drifting_head.DRIFT_HALF_M + 1e-6).all()
    step = np.linalg.norm(np.diff(paths, axis=1), axis=2) / exp.task.wc.config.sim.tick_s
    assert step.max() < 0.03 * (1 + 1e-4) and np.median(step) > 0.97 * 0.03  # the config's 3 cm/s
    straw = servo.build("straw")
    np.testing.assert_allclose(np.asarray(exp.scenarios.q0), np.asarray(straw.scenarios.q0))
    assert exp.task.criterion == straw.task.criterion == "mouth"


def test_start_poses_are_solved_once_per_kinematics():
    """servo._ik_starts reuses a solve when the arm's kinematics and the inputs are the same
    (configs differing elsewhere), solves again when the kinematics differ (another mount
    height), returns what the uncached solve returns bit for bit, and hands out copies."""
    base = C.Config()
    wc = workcell.load(base)
    other = workcell.load(C.replace(base, {"experiment.horizon_s": 3.0, "master.hysteresis_m": 0.05}))
    mounted = workcell.load(C.replace(base, {"workcell.mount_height_m": 1.5}))
    assert other is not wc
    tips = servo.ball_waypoints()[:3]
    axes = np.tile(servo.TOWARD_OPERATOR, (3, 1))
    key = servo._ik_key(wc, tips, axes, wc.home_q)
    assert servo._ik_key(other, tips, axes, other.home_q) == key
    assert servo._ik_key(mounted, tips, axes, mounted.home_q) != key
    assert servo._ik_key(wc, tips + np.float32(1e-3), axes, wc.home_q) != key
    assert servo._ik_key(wc, tips.astype(np.float64), axes, list(wc.home_q)) == key  # as solved: float32
    q = servo._ik_starts(wc, tips, axes, wc.home_q)
    np.testing.assert_array_equal(q, servo._solve_starts(wc, tips, axes, wc.home_q))
    q[:] = 0.0  # a copy: the cached poses are untouched
    again = servo._ik_starts(other, tips, axes, other.home_q)
    assert servo._STARTS[key] is not again and np.array_equal(again, servo._STARTS[key]) and np.any(again != 0.0)


@pytest.mark.parametrize("name", servo.EXPERIMENTS)
def test_every_experiment_config_builds(name):
    cfg = C.load(ROOT / "configs" / f"{name}.toml")
    assert cfg.experiment.name == name
    exp = servo.build(name, cfg, repeats=int(cfg.experiment.repeats))
    n = len(exp.labels)
    assert exp.scenarios.q0.shape == (n, 6) and exp.scenarios.target_pos_m.shape == (n, exp.task.n_ticks, 3)
    assert np.all(np.isfinite(np.asarray(exp.scenarios.q0)))
    expected = {
        "ball": 22,
        "bullseye": 24,
        "straw": 24,
        "hand": 12,
        "free": 8,
        "moving": 22,
        "moving_hand": 12,
        "drifting_head": 24,
    }[name]
    assert n == expected  # the paper's protocol sizes (bulls-eye: 3 x 4 x 2; straw: 24; hand: 12)


def test_wilson_interval():
    lo, hi = stats.wilson(19, 20)
    assert lo < 0.95 < hi and 0.7 < lo < 0.8
    assert stats.wilson(0, 10)[0] == 0.0 and stats.wilson(10, 10)[1] == 1.0


def test_rows_put_the_paper_beside_ours():
    m = {k: np.zeros((2, 4)) for k in ("time_to_goal_s", "iterations", "accuracy_m")}
    m["success"] = np.array([[True, True, True, False], [True, False, False, False]])
    m["failed"] = np.zeros((2, 4), bool)
    m["time_to_goal_s"][:] = 5.0
    rows = table1.rows_for("ball", m)
    assert rows[0]["success_rate"] == 0.75 and rows[1]["success_rate"] == 0.25
    assert rows[0]["paper_success_rate"] == 0.95 and rows[0]["diff_success_rate"] == pytest.approx(-0.2)
    assert rows[0]["time_to_goal_s"] == 5.0 and rows[0]["diff_time_to_goal_s"] == pytest.approx(-4.0)


def test_hand_rows_report_the_3cm_criterion_and_early_releases():
    """4 hand rollouts per mode: 2 of 4 within 3 cm and 1 of 4 released early (hybrid); none
    (Kinect-only). The other experiments' rows leave them empty."""
    m = {k: np.zeros((2, 4)) for k in ("time_to_goal_s", "iterations", "accuracy_m")}
    m["success"] = np.array([[True, True, False, False], [False, False, False, False]])
    m["failed"] = np.zeros((2, 4), bool)
    m["within_3cm"] = np.array([[True, False, True, False], [False] * 4])
    m["early_release"] = np.array([[False, False, False, True], [False] * 4])
    rows = table1.rows_for("hand", m)
    assert rows[0]["success_rate_3cm"] == 0.5 and rows[0]["early_release_rate"] == 0.25
    assert rows[1]["success_rate_3cm"] == 0.0 and rows[1]["early_release_rate"] == 0.0
    assert table1.rows_for("ball", m)[0]["success_rate_3cm"] is None


def test_mean_abs_relative_difference_by_hand():
    """Ball rows: hybrid success 0.75 vs 0.95 (0.2 / 0.95), time 5 vs 9 s (4 / 9), iterations
    0 vs 11 (1); Kinect-only 0.25 vs 0.68, 5 vs 10.2 s, 0 vs 12."""
    m = {k: np.zeros((2, 4)) for k in ("time_to_goal_s", "iterations", "accuracy_m")}
    m["success"] = np.array([[True, True, True, False], [True, False, False, False]])
    m["failed"] = np.zeros((2, 4), bool)
    m["time_to_goal_s"][:] = 5.0
    mard, n = table1.mean_abs_relative_difference(table1.rows_for("ball", m))
    hand = np.mean([0.2 / 0.95, 4 / 9, 1.0, 0.43 / 0.68, 5.2 / 10.2, 1.0])
    assert n == 6 and mard == pytest.approx(hand)


@pytest.mark.e2e
def test_hvs_run_end_to_end(tmp_path, capsys):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text('[experiment]\nname = "bullseye"\nhorizon_s = 1.0\n[planner]\nexecution = "kinematic"\n')
    out = tmp_path / "out"
    assert cli.main(["run", str(cfg), "--out", str(out), "--mode", "hybrid"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["experiment"] == "bullseye" and [r["rollouts"] for r in s["rows"]] == [12]
    assert s["provenance"]["argv"][:2] == ["hvs", "run"] and s["provenance"]["lock_matches"]
    assert (out / "summary.md").read_text().startswith("| scenario")
    assert not (out / "table1.md").exists()  # one experiment's rows are not Table 1
    df = hvs_jax.load_results(out)  # per rollout, the same from the CSV and the parquet file
    assert len(df) == 12 and set(df["mode"]) == {"hybrid"} and df.attrs["command"] == "run"
    done = df["success"] & ~df["failed"]
    assert df.loc[done, "time_to_goal_s"].notna().all() and df.loc[~done, "time_to_goal_s"].isna().all()
    assert np.isfinite(df["min_distance_mm"]).all()
    with open(out / "results.csv") as f:
        assert sum(1 for _ in f) == 13


def test_unknown_experiment_exits_2(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[experiment]\nname = "juggling"\n')
    assert cli.main(["run", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "experiment.name" in capsys.readouterr().err


def test_straw_starts_scales_the_starts_and_restores_them(monkeypatch):
    """benchmarks/straw_starts.py: the straw's Table 1 rows with every start offset scaled, the
    builder's cache cleared so the scaled starts are built, and the module's starts restored."""
    from benchmarks import straw_starts
    from hvs_jax.experiments import straw

    seen = []

    def fake_run(cfg, seed, experiments):
        seen.append((straw.STARTS_M.copy(), experiments, servo.build.cache_info().currsize))
        return []

    base = straw.STARTS_M.copy()
    monkeypatch.setattr(table1, "run", fake_run)
    assert straw_starts.rows_at(C.Config(), 2.0, seed=0) == []
    np.testing.assert_array_equal(seen[0][0], 2.0 * base)
    assert seen[0][1] == ("straw",) and seen[0][2] == 0
    np.testing.assert_array_equal(straw.STARTS_M, base)
