"""Gradient estimators for `hvs tune` (issue 16): pathwise, Gaussian-smoothed and their blend.

The loop is piecewise smooth: segment boundaries fall on ticks, the Master switches, rays
enter the target. Through such dynamics the pathwise (reparameterised, first-order)
gradient is the derivative within the piece and misses the jumps between pieces (bias); a
zeroth-order estimate of the gradient of the Gaussian-smoothed objective sees them
(Suh, Simchowitz, Zhang, Tedrake, "Do Differentiable Simulators Give Better Policy
Gradients?", ICML 2022; docs/estimators.md):

    F_sigma(u) = E_eps[ f(u + sigma eps) ],   eps ~ N(0, I_k)

    grad F_sigma(u) = E[ (f(u + sigma eps) - f(u - sigma eps)) eps / (2 sigma) ]   (antithetic)

Each sample here is one *pair* of rollouts of the same scenario (common random numbers: the
same noise key at u + sigma eps and u - sigma eps), so a batch of B rollouts gives B / 2
independent samples. The blend (the paper's "alpha-order" gradient) is

    g_blend = w g_pathwise + (1 - w) g_smoothed,   w = v_smoothed / (v_pathwise + v_smoothed)

the weight that minimises the variance of two independent unbiased estimates, capped so the
pathwise estimate's measured disagreement with the smoothed one, w ||g_p - g_s||, stays within
a bias budget gamma less the disagreement's own 95% noise (the paper's robustness check on
the interpolation).

Pure numpy: every function takes the per-sample gradients the loop produced.
"""

from __future__ import annotations

import numpy as np

Z95 = 1.96  # two-sided 95% normal quantile, for the blend's noise allowance


def antithetic_samples(f_plus, f_minus, eps, sigma: float) -> np.ndarray:
    """(m, k) per-pair estimates (f(u + s eps_j) - f(u - s eps_j)) eps_j / (2 s) of grad F_sigma.

    f_plus, f_minus: (m,) the objective's per-rollout terms at u +- sigma eps_j (the same
    scenario for both of a pair); eps: (m, k) standard normal draws; sigma: the smoothing
    radius in the units of u.
    """
    d = np.asarray(f_plus, np.float64) - np.asarray(f_minus, np.float64)
    return d[:, None] * np.asarray(eps, np.float64) / (2.0 * sigma)


def mean_and_variance(samples) -> tuple[np.ndarray, float]:
    """The mean (k,) of per-sample gradients (m, k) and the variance of that mean,
    tr Cov / m (the expected squared distance of the mean from its expectation)."""
    s = np.asarray(samples, np.float64)
    m = s.shape[0]
    if m < 2:
        return s.mean(axis=0), float("inf")
    return s.mean(axis=0), float(np.sum(s.var(axis=0, ddof=1)) / m)


def blend_weight(g_pathwise, v_pathwise: float, g_smoothed, v_smoothed: float, gamma: float) -> float:
    """The pathwise estimate's weight w in [0, 1] (module docstring).

    w* = v_s / (v_p + v_s) minimises Var(w g_p + (1 - w) g_s) for independent estimates; it is
    kept when w* ||g_p - g_s|| <= gamma - eps, eps = 1.96 sqrt(v_p + v_s) the 95% noise of the
    difference, else cut to (gamma - eps) / ||g_p - g_s|| (0 when the budget is spent by noise).
    """
    if not np.isfinite(v_smoothed):
        return 1.0
    if not np.isfinite(v_pathwise):
        return 0.0
    total = v_pathwise + v_smoothed
    w = 0.5 if total == 0 else v_smoothed / total
    gap = float(np.linalg.norm(np.asarray(g_pathwise, np.float64) - np.asarray(g_smoothed, np.float64)))
    budget = gamma - Z95 * np.sqrt(total)
    if w * gap <= budget:
        return float(w)
    return float(np.clip(budget / gap, 0.0, w)) if gap > 0 else float(w)


def blend(g_pathwise, v_pathwise: float, g_smoothed, v_smoothed: float, gamma: float):
    """(g, v, w): the blended estimate w g_pathwise + (1 - w) g_smoothed, its variance
    w^2 v_pathwise + (1 - w)^2 v_smoothed (independent estimates), and w = `blend_weight`."""
    w = blend_weight(g_pathwise, v_pathwise, g_smoothed, v_smoothed, gamma)
    g = w * np.asarray(g_pathwise, np.float64) + (1.0 - w) * np.asarray(g_smoothed, np.float64)
    return g, w * w * v_pathwise + (1.0 - w) ** 2 * v_smoothed, w
