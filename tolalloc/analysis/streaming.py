"""Statistics that merge block by block in bounded memory, and merge the same
way whatever the order blocks were computed in (they are merged in block order).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Log-spaced histogram of worst |pixel error|: 1e-9 to 1e6 px, 4000 bins a
#: decade (quantiles to 0.06 % relative), plus an underflow bin for exact zeros.
HIST_LOW_EXP, HIST_HIGH_EXP, HIST_PER_DECADE = -9, 6, 4000
HIST_BINS = (HIST_HIGH_EXP - HIST_LOW_EXP) * HIST_PER_DECADE + 2


def histogram(values) -> np.ndarray:
    """Counts of ``values`` (>= 0) in the fixed log bins; bin 0 is [0, 1e-9)."""
    with np.errstate(divide="ignore"):
        pos = (np.log10(values) - HIST_LOW_EXP) * HIST_PER_DECADE
    idx = np.where(values > 0, np.floor(np.nan_to_num(pos, neginf=-1.0)) + 1, 0)
    idx = np.clip(idx, 0, HIST_BINS - 1).astype(np.int64)
    return np.bincount(idx, minlength=HIST_BINS)


def bin_edges() -> np.ndarray:
    """Edges of the histogram's bins 1 .. HIST_BINS - 1 (bin 0 is [0, first edge))."""
    exps = HIST_LOW_EXP + np.arange(HIST_BINS) / HIST_PER_DECADE
    return 10.0**exps


def quantile(counts: np.ndarray, q: float) -> float:
    """The ``q`` quantile from histogram counts, interpolated within its bin."""
    total = counts.sum()
    target = q * total
    cum = np.cumsum(counts)
    k = int(np.searchsorted(cum, target, side="left"))
    if k == 0:
        return 0.0
    edges = bin_edges()
    lo, hi = edges[k - 1], edges[min(k, HIST_BINS - 1)]
    before = cum[k] - counts[k]
    frac = (target - before) / counts[k] if counts[k] else 1.0
    return float(lo * (hi / lo) ** frac)


@dataclass
class Moments:
    """Count, mean and sum of squared deviations per field point (Chan et al.)."""

    n: int
    mean: np.ndarray
    m2: np.ndarray

    @classmethod
    def of(cls, values):
        """From a block of values, shape (n, ...)."""
        mean = values.mean(axis=0)
        return cls(values.shape[0], mean, ((values - mean) ** 2).sum(axis=0))

    def merge(self, other: Moments) -> Moments:
        n = self.n + other.n
        delta = other.mean - self.mean
        mean = self.mean + delta * (other.n / n)
        m2 = self.m2 + other.m2 + delta**2 * (self.n * other.n / n)
        return Moments(n, mean, m2)

    @property
    def std(self):
        return np.sqrt(self.m2 / max(self.n - 1, 1))
