"""The loop's relaxation (hvs tune): the soft surrogates by hand, the discrete-path checksum, and
the relaxed loop at vanishing temperatures against the hard one."""

import dataclasses

import jax
import numpy as np
import pytest

from hvs_jax import batching, config, loop, metrics
from hvs_jax.experiments import servo

TOL_M = loop.SUCCESS_TOL_M
TICK_S = 0.1
TINY_M = 1e-6  # a temperature at which every sigmoid of a metre-scale margin is 0 or 1 in float32


def _run_soft(distances_m, counts, relax):
    m, t = np.float32(metrics.NO_DISTANCE_M), np.float32(0.0)
    oks = []
    for d, c in zip(distances_m, counts):
        m, ok, t = loop.soft_progress(m, t, np.float32(d), c, TOL_M, TICK_S, relax)
        oks.append(float(ok))
    return float(m), oks, float(t)


def test_soft_progress_by_hand():
    """At small temperatures: m is the running min of the counted distances, success its step
    at the tolerance, and the soft time the time before the first success."""
    relax = loop.Relaxation(success_temperature_m=TINY_M, softmin_temperature_m=TINY_M)
    d = [0.002, 0.02, 0.01, 0.004, 0.008, 0.001]
    counts = [False, True, True, True, True, True]  # the first tick is before the goal tick
    m, oks, t = _run_soft(d, counts, relax)
    assert m == pytest.approx(0.001, abs=1e-5)
    assert oks == [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]
    assert t == pytest.approx(3 * TICK_S)


def test_hovering_outside_the_tolerance_is_not_a_success():
    """15 s at 10 mm from the ball (twice the tolerance) stays a soft failure at the default
    temperatures, and coming within 3 mm once is a soft success."""
    relax = loop.Relaxation()
    _, oks, t = _run_soft([0.010] * 150, [True] * 150, relax)
    assert oks[-1] < 0.15 and t > 0.85 * 150 * TICK_S
    _, oks, _ = _run_soft([0.010] * 75 + [0.003] + [0.010] * 74, [True] * 150, relax)
    assert oks[-1] > 0.7


def test_event_code_sets_one_bit_per_flag():
    assert int(metrics.event_code(True, False, True)) == 0b101
    assert int(metrics.event_code(False, False, False, True)) == 0b1000


@pytest.mark.e2e
def test_relaxed_at_vanishing_temperatures_is_the_hard_loop(monkeypatch):
    """Relaxation(1e-6 m everywhere, the depth planes kept): the Master's probability is 0 or 1,
    the discount steps at 2 cm, so every metric (bar the checksum, which leaves out the relaxed
    Master's choice) and the estimate s per tick are the hard loop's. Both plan densely, as the
    relaxed loop always does (the hard loop's gathered plan stage differs from it by float32
    rounding, tests/test_batching.py), so the comparison is bit for bit."""
    where = batching.where_needed
    monkeypatch.setattr(batching, "where_needed", lambda *a, **k: where(*a, **{**k, "dense": True}))
    exp = servo.build("ball", config.Config(), seed=1, horizon_s=3.0, execution="kinematic")
    relaxed = dataclasses.replace(exp.task, relax=loop.Relaxation(TINY_M, TINY_M, TINY_M, TINY_M, dither_depth=False))
    p = loop.default_params(exp.task.wc.config)
    sc = jax.tree.map(lambda x: x[:2], exp.scenarios)

    def run(task):
        return jax.jit(jax.vmap(lambda s: loop.rollout(task, p, s, trace=True)))(sc)

    (m_hard, tr_hard), (m_soft, tr_soft) = run(exp.task), run(relaxed)
    for f in dataclasses.fields(loop.Metrics):
        if f.name in ("events", "soft_min_distance_m", "soft_success", "soft_time_s"):
            continue  # the soft metrics' temperatures differ by design
        np.testing.assert_array_equal(getattr(m_hard, f.name), getattr(m_soft, f.name), err_msg=f.name)
    np.testing.assert_allclose(tr_hard.s_m, tr_soft.s_m, atol=1e-6)
    np.testing.assert_array_equal(tr_hard.mode, tr_soft.mode)
