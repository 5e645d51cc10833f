"""The report intervals (hvs_jax.stats) against exact references.

`bootstrap_median`'s percentile interval is checked against the ideal bootstrap (infinitely
many resamples), known in closed form for the median: of n (odd) distinct values
x_(1) < ... < x_(n), a resample's median is at most x_(k) when at least (n + 1) / 2 of its n
draws are, so P(median <= x_(k)) = P(Binomial(n, k / n) >= (n + 1) / 2) (Efron 1979, Sec. 3).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as sps

from hvs_jax import stats

N = 801  # odd; the values 0 .. N-1: an order statistic's index is its value
RESAMPLES = 10_000
# Monte Carlo tolerance on the percentile's level: MC_SIGMAS standard errors of an empirical
# quantile of RESAMPLES draws, sqrt(q (1 - q) / RESAMPLES), plus one resample's share.
MC_SIGMAS = 4.0


def _ideal_quantile(q: float) -> int:
    """The ideal bootstrap's q-quantile of the median of 0 .. N-1: the least k with F(k) >= q."""
    k = np.arange(N)
    cdf = sps.binom.sf((N - 1) // 2, N, (k + 1) / N)  # P(at least (N + 1) / 2 draws <= k)
    return int(k[np.searchsorted(cdf, q)])


def _band(q: float) -> tuple[int, int]:
    d = MC_SIGMAS * np.sqrt(q * (1 - q) / RESAMPLES) + 1 / RESAMPLES
    return _ideal_quantile(q - d), _ideal_quantile(q + d)


@pytest.mark.parametrize("level", [0.95, 0.8])
def test_the_bootstrap_interval_puts_half_the_rest_in_each_tail(level):
    x = np.random.default_rng(1).permutation(N).astype(float)
    lo, hi = stats.bootstrap_median(x, resamples=RESAMPLES, level=level)
    tail = (1 - level) / 2
    lo_band, hi_band = _band(tail), _band(1 - tail)
    assert lo_band[0] <= lo <= lo_band[1], (lo, lo_band)
    assert hi_band[0] <= hi <= hi_band[1], (hi, hi_band)
    # The bands are narrow enough to tell a one-sided tail of (1 - level) apart.
    assert _band(1 - level)[0] > lo_band[1] and _band(level)[1] < hi_band[0]


def test_the_default_interval_is_the_95_percent_one():
    x = np.random.default_rng(2).permutation(N).astype(float)
    lo, hi = stats.bootstrap_median(x)  # 1000 resamples: a wider band
    d = MC_SIGMAS * np.sqrt(0.025 * 0.975 / stats.BOOTSTRAP_RESAMPLES) + 1 / stats.BOOTSTRAP_RESAMPLES
    assert _ideal_quantile(0.025 - d) <= lo <= _ideal_quantile(0.025 + d)
    assert _ideal_quantile(0.975 - d) <= hi <= _ideal_quantile(0.975 + d)
