"""Statistics that merge block by block in bounded memory, and merge the same
way whatever the order blocks were computed in (they are merged in block order);
and the runs of field points a block is computed in, sized to a memory limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tolalloc.arguments import format_bytes, memory
from tolalloc.errors import ParameterError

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


#: The fewest points a run may have before a limit is refused as too small
#: (fewer would spend the time in Python, not in the model).
MIN_POINTS = 64


def block_points(m: int, limit: int, work: float, kept: float, base: float, what: str) -> int:
    """Points per run so that ``base + m kept + work b <= limit``.

    Parameters
    ----------
    m : int
        Field points.
    limit : int
        The memory limit, bytes.
    work, kept, base : float
        Bytes per point of a run (its working memory), bytes kept per point for
        the whole computation, and bytes before any point.
    what : str
        The computation, for the message (``"a Monte Carlo run"``).

    Returns
    -------
    int
        ``b``, from ``min(m, MIN_POINTS)`` to ``m``.

    Raises
    ------
    ParameterError
        (``max_memory``) Not even ``min(m, MIN_POINTS)`` points fit: the
        message gives the memory needed and the limit.
    """
    free = limit - base - m * kept
    smallest = min(m, MIN_POINTS)
    if free < smallest * work:
        need = base + m * kept + smallest * work
        raise ParameterError(
            "max_memory",
            f"{what} over {m} field points needs at least {format_bytes(need, up=True)}, "
            f"more than the limit of {format_bytes(limit)}",
        )
    return int(min(m, free // work))


def point_slices(m: int, size: int) -> list[slice]:
    """Runs ``0:size, size:2 size, ...`` covering ``m`` points."""
    return [slice(a, min(a + size, m)) for a in range(0, m, max(1, int(size)))]


def machines_per_block(m: int, limit: int, row_bytes: float, base: float, most: int) -> int:
    """Machines per block of an output with ``m`` rows a machine, within ``limit`` bytes.

    Parameters
    ----------
    m : int
        Rows per machine (the points evaluated).
    limit : int
        The memory limit, bytes.
    row_bytes, base : float
        Bytes per row of a block while it is built and written, and before any.
    most : int
        The usual block (the seeding block of 2048 machines).

    Returns
    -------
    int
        From 1 to ``most``.

    Raises
    ------
    ParameterError
        (``max_memory``) Not even one machine fits: the message gives both sizes.
    """
    size = int((limit - base) // (m * row_bytes)) if limit > base else 0
    if size < 1:
        raise ParameterError(
            "max_memory",
            f"one machine's {m} rows need at least {format_bytes(base + m * row_bytes)}, "
            f"more than the limit of {format_bytes(limit)}",
        )
    return min(size, most)


#: Bytes per output row of ``evaluate`` while a block is built and written
#: (measured: about 1.3 KiB as JSON records, 0.4 KiB as CSV; with a margin).
EVALUATE_ROW_BYTES = {"json": 2048, "csv": 768}
#: The most machines an evaluate block takes (the seeding block's size).
EVALUATE_BLOCK = 2048


def evaluate_block(m: int, max_memory: int | str | None = None, as_json: bool = False) -> int:
    """Machines per block of ``evaluate`` at ``m`` points within ``max_memory``.

    Returns
    -------
    int
        From 1 to :data:`EVALUATE_BLOCK`; the output does not depend on it.

    Raises
    ------
    ParameterError
        (``max_memory``) Not even one machine's ``m`` rows fit.
    """
    limit = memory("max_memory", max_memory)
    row = EVALUATE_ROW_BYTES["json" if as_json else "csv"]
    return machines_per_block(m, limit, row, 320 * 2**20, EVALUATE_BLOCK)
