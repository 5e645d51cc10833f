"""The tuner's gradient estimators (hvs_jax/estimators.py, tune.Smoothed, tune.pathwise_estimate):
against finite differences on smooth toy objectives, unbiased on the loop, and the blend's weight."""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import estimators as study
from hvs_jax import estimators, tune

DATA = Path(__file__).parent / "data"
Z_TOL = 4.0  # a Monte Carlo mean within this many standard errors of its reference
FD_RTOL = 1e-3  # pathwise (float32 autodiff) against a float64 central difference
FD_H = 1e-4  # central-difference step on the toys, units of u
LOOP_Z_TOL = 3.0  # on the loop: |smoothed - reference| within this many combined standard errors
LOOP_SIGNAL_Z = 2.0  # ... and the reference itself this many standard errors from zero (else the test proves nothing)

OMEGA = np.array([3.0, -2.0])  # the toy f(u) = sin(omega . u + phase_case)
PHASES = np.linspace(0.0, 1.0, 5)  # one per toy "scenario"


def toy_f(u, case):
    return np.sin(np.asarray(u, np.float64) @ OMEGA + PHASES[case])


def toy_smoothed(u, sigma):
    """F_sigma(u) = E sin(omega . (u + sigma eps) + phase), exactly: the mean over scenarios of
    sin(omega . u + phase) exp(-sigma^2 |omega|^2 / 2)."""
    return float(np.mean(np.sin(u @ OMEGA + PHASES)) * np.exp(-0.5 * sigma**2 * OMEGA @ OMEGA))


def central_difference(fn, u, h=FD_H):
    u = np.asarray(u, np.float64)
    return np.array([(fn(u + h * e) - fn(u - h * e)) / (2 * h) for e in np.eye(u.size)])


class ToyHard:
    """Stands in for tune.HardObjective: `at(u_batch, cases)` and `n`."""

    n = PHASES.size

    def at(self, u_batch, cases):
        return toy_f(u_batch, np.asarray(cases))


class ToyRelaxed:
    """Stands in for tune.Objective: per_rollout(u) -> (terms, gradients, checksums), by jax.grad."""

    n = PHASES.size

    def __init__(self, noise=0.0):
        self.noise = noise  # per-rollout gradient spread (a zero-mean term linear in u)

    def per_rollout(self, u):
        spread = self.noise * (np.arange(self.n) - (self.n - 1) / 2)

        def term(u, phase, s):
            return jnp.sin(u @ jnp.asarray(OMEGA, jnp.float32) + phase) + s * jnp.sum(u)

        v, g = jax.vmap(jax.value_and_grad(term), in_axes=(None, 0, 0))(
            jnp.asarray(u, jnp.float32), jnp.asarray(PHASES, jnp.float32), jnp.asarray(spread, jnp.float32)
        )
        return np.asarray(v), np.asarray(g), np.zeros(self.n, np.uint32)


U_TOY = np.array([0.3, 0.6])
SIGMA_TOY = 0.1


def test_smoothed_matches_finite_differences_of_the_smoothed_toy():
    """tune.Smoothed's antithetic estimate from many pairs == the central difference of the
    closed-form F_sigma, within Z_TOL standard errors; and not the unsmoothed gradient."""
    sm = tune.Smoothed(ToyHard(), 200_000, SIGMA_TOY, np.random.default_rng(0))
    est = sm.estimate(U_TOY)
    want = central_difference(lambda u: toy_smoothed(u, SIGMA_TOY), U_TOY)
    se = np.sqrt(est["variance"])
    assert est["rollouts"] == 400_000
    assert np.linalg.norm(est["grad"] - want) <= Z_TOL * se, (est["grad"], want, se)
    unsmoothed = central_difference(lambda u: toy_smoothed(u, 0.0), U_TOY)
    assert np.linalg.norm(unsmoothed - want) > 10 * se  # the toy can tell smoothed from not


def test_smoothed_cycles_through_the_training_rollouts():
    sm = tune.Smoothed(ToyHard(), 3, SIGMA_TOY, np.random.default_rng(0))
    sm.estimate(U_TOY)
    assert sm.next_case == 3
    sm.estimate(U_TOY)
    assert sm.next_case == 1  # (3 + 3) % 5


def test_pathwise_matches_finite_differences_on_a_smooth_toy():
    est = tune.pathwise_estimate(ToyRelaxed(), U_TOY)
    want = central_difference(lambda u: float(np.mean(toy_f(u, np.arange(PHASES.size)))), U_TOY)
    np.testing.assert_allclose(est["grad"], want, rtol=FD_RTOL)
    assert est["rollouts"] == PHASES.size


def test_variance_of_the_mean():
    """mean_and_variance: tr Cov / m, checked on samples of known covariance."""
    rng = np.random.default_rng(1)
    s = rng.normal(size=(100_000, 2)) * np.array([1.0, 3.0])
    mean, v = estimators.mean_and_variance(s)
    np.testing.assert_allclose(v * s.shape[0], 10.0, rtol=0.02)
    assert estimators.mean_and_variance(s[:1])[1] == float("inf")


@pytest.mark.parametrize("v_pathwise, v_smoothed", [(1.0, 1.0), (1.0, 9.0), (9.0, 1.0), (0.01, 4.0)])
def test_blend_weight_is_the_inverse_variance_weight_when_unbiased(v_pathwise, v_smoothed):
    g = np.array([0.2, -0.1])
    w = estimators.blend_weight(g, v_pathwise, g, v_smoothed, gamma=0.1)
    assert w == pytest.approx(v_smoothed / (v_pathwise + v_smoothed))


def test_blend_weight_is_cut_when_the_estimates_disagree():
    gp, gs = np.array([1.0, 0.0]), np.array([0.0, 0.0])
    v = 1e-6
    w = estimators.blend_weight(gp, v, gs, v, gamma=0.1)  # w* = 0.5; 0.5 * 1 > 0.1 - noise
    assert w == pytest.approx(0.1 - estimators.Z95 * np.sqrt(2 * v), rel=1e-6)
    assert estimators.blend_weight(gp, 1.0, gs, 1.0, gamma=0.1) == 0.0  # noise spends the budget
    assert estimators.blend_weight(gp, v, gs, float("inf"), 0.1) == 1.0
    assert estimators.blend_weight(gp, float("inf"), gs, v, 0.1) == 0.0


def test_blend_weight_tracks_the_measured_variances():
    """tune's blend on the toys: more spread in the per-rollout pathwise gradients (a zero-mean
    term, so still unbiased) -> a smaller pathwise weight, each v_s / (v_p + v_s) as measured."""
    spec = _toy_spec(estimator="blend", pairs=2000, blend_gamma=10.0)
    weights = []
    for noise in (0.0, 1.0, 5.0):
        est = tune.estimator_fn(spec, ToyRelaxed(noise), ToyHard())(U_TOY)
        p = tune.pathwise_estimate(ToyRelaxed(noise), U_TOY)
        sm = tune.Smoothed(ToyHard(), 2000, SIGMA_TOY, np.random.default_rng(spec.sample_seed)).estimate(U_TOY)
        assert est["weight"] == pytest.approx(sm["variance"] / (p["variance"] + sm["variance"]), rel=1e-6)
        assert est["rollouts"] == PHASES.size + 4000
        weights.append(est["weight"])
    assert weights[0] > weights[1] > weights[2] > 0


def _toy_spec(**kw):
    spec = tune.load_spec(DATA / "tune_small.toml")
    return dataclasses.replace(spec, sigma=SIGMA_TOY, **kw)


def test_bad_estimator_settings_are_config_errors(tmp_path):
    from hvs_jax.config import ConfigError

    for text, message in [
        ("[tune]\nestimator = 'newton'\n", "unknown value 'newton'"),
        ("[tune]\nexecution = 'warp'\n", "unknown value 'warp'"),
        ("[tune]\nsigma = 0\n", "sigma"),
        ("[tune]\npairs = 0\n", "pairs must be an integer"),
        ("[tune]\nchunk = 0\n", "chunk must be an integer"),
    ]:
        p = tmp_path / "t.toml"
        p.write_text(text)
        with pytest.raises(ConfigError, match=message):
            tune.load_spec(p)
    with pytest.raises(ConfigError, match="unknown value 'newton'"):
        tune.load_spec(DATA / "tune_small.toml", estimator="newton")


# ---------------------------------------------------------------- on the loop (the small tune case)

LOOP_U = np.array([0.7])  # alpha ~ 0.7: the 8 s actions of tune_small.toml succeed or not with alpha
LOOP_SIGMA = 0.2
LOOP_DRAWS = 32  # per training rollout: 4 x 32 = 128 pairs, and 128 per side of the reference


@pytest.fixture(scope="module")
def hard_small():
    return tune.HardObjective(tune.load_spec(DATA / "tune_small.toml"))


@pytest.mark.e2e
def test_smoothed_is_unbiased_for_the_smoothed_hard_objective_on_the_loop(hard_small):
    """On the hard loop (MJX physics, the paper's rules): the antithetic estimate from 128 pairs
    agrees with the central difference of F_sigma from 2 x 128 rollouts (benchmarks.estimators'
    reference, other draws) within LOOP_Z_TOL combined standard errors."""
    rng = np.random.default_rng(7)
    ref = study.reference_gradient(hard_small, LOOP_U, LOOP_SIGMA, LOOP_DRAWS, rng)
    sm = tune.Smoothed(hard_small, LOOP_DRAWS * hard_small.n, LOOP_SIGMA, rng).estimate(LOOP_U)
    se = np.sqrt(ref["stderr"] ** 2 + sm["variance"])
    assert abs(ref["grad"][0]) >= LOOP_SIGNAL_Z * ref["stderr"][0], ref  # the objective has a slope here
    assert abs(sm["grad"][0] - ref["grad"][0]) <= LOOP_Z_TOL * se[0], (sm, ref)
    assert np.isfinite(sm["grad"]).all()
