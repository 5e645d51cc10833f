"""`hvs bench`'s side-by-side timing: what it times and in which order (its numbers are the
benchmark's business, never asserted here)."""

import numpy as np

from hvs_jax import bench, parallel

STEPS = 150  # the shape of test_physics's rollout, so the two share one compiled program
MJX_VS_C_TOL_RAD = 1e-3  # float32 MJX against float64 C over 150 implicit steps (test_physics)


def test_interleaved_timing_alternates_the_order():
    """Each round runs every callable once, in the dict's order and then in reverse; the best time
    of each is kept."""
    calls = []
    fns = {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}
    best = bench.interleaved_best(fns, 3)
    assert calls == ["a", "b", "b", "a", "a", "b"]
    assert best.keys() == fns.keys() and all(0 < t < 1 for t in best.values())


def test_paired_ratio_is_the_median_of_each_rounds_ratio():
    """Rounds of (a, b) times 1/2, 4/1, 3/3: per-round ratios 0.5, 4, 1, median 1; the best times'
    ratio (1/1) would pair the first round's a with the second round's b."""
    times = [{"a": 1.0, "b": 2.0}, {"a": 4.0, "b": 1.0}, {"a": 3.0, "b": 3.0}]
    assert bench.paired_ratio(times, "a", "b") == 1.0
    assert bench.paired_ratio(times[:2], "b", "a") == (2.0 + 0.25) / 2


def test_physics_side_by_side_times_the_same_rollouts(wc):
    """MJX and mujoco.rollout timed in turn per round, on the same initial states and references:
    their final joints agree as test_physics's MJX-against-C check does."""
    batch, rounds = parallel.padded_size(4), 2
    out = bench.physics_side_by_side(wc, batch, STEPS, seed=0, rounds=rounds)
    assert len(out["ratio_per_round"]) == rounds and all(r > 0 for r in out["ratio_per_round"])
    assert out["mjx_vs_native"] == np.median(out["ratio_per_round"])
    assert out["mjx_steps_per_s"] > 0 and out["native_steps_per_s"] > 0
    assert out["mjx_qpos"].shape == out["native_qpos"].shape == (batch, 6)
    q0, _ = bench._physics_inputs(wc, batch, STEPS, 0)
    assert np.max(np.abs(out["native_qpos"] - q0)) > 0.05  # the servos moved the arm
    np.testing.assert_allclose(out["mjx_qpos"], out["native_qpos"], atol=MJX_VS_C_TOL_RAD)
