"""Interval estimates for the reports (Table 1, sweeps, tuning): host-side, numpy.

`wilson` for success rates (Wilson 1927, the score interval: sound at 0/n and n/n, where
the normal approximation is not); `bootstrap_median` for medians of a few dozen values
(percentile bootstrap with a fixed seed, so a report is the same on every run).
"""

from __future__ import annotations

import math

import numpy as np

Z95 = 1.96  # two-sided 95% standard normal quantile
BOOTSTRAP_RESAMPLES = 1000
BOOTSTRAP_SEED = 0


class Undefined(Exception):
    """A result that does not exist for this input (e.g. a median of no detection): the
    command line says so in one line and exits 1, never printing a placeholder number."""


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of a success rate k/n; (0, 1) for n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # exact at the ends: centre - half is 0 at k = 0 (and centre + half 1 at k = n) but rounds to ~1e-17
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


def bootstrap_median(
    x, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED, level: float = 0.95
) -> tuple[float, float]:
    """Percentile-bootstrap interval (lo, hi) of the median of x (1-D, non-empty)."""
    x = np.asarray(x, float)
    b = np.random.default_rng(seed).choice(x, (resamples, x.size)).astype(float)
    tail = 100 * (1 - level) / 2
    lo, hi = np.percentile(np.median(b, axis=1), [tail, 100 - tail])
    return float(lo), float(hi)
