"""The Monte Carlo engine: machines drawn within their bands, pushed through the
exact model, reduced to yield and pixel-error statistics block by block.

Samples come in blocks of :data:`BLOCK_SIZE`; block ``b`` draws from a generator
seeded by ``SeedSequence(seed, spawn_key=(b,))`` (the ``b``-th child of
``SeedSequence(seed).spawn``), and block statistics are merged in block order,
so the numbers never depend on how blocks are scheduled or grouped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tolalloc.analysis.backends import LocalBackend
from tolalloc.analysis.sampling import InputSpace, space_for
from tolalloc.analysis.streaming import HIST_BINS, Moments, histogram
from tolalloc.errors import TolallocError
from tolalloc.progress import progress

BLOCK_SIZE = 2048
AUTO = {
    "start": 16 * BLOCK_SIZE,
    "max": 10_000_000,
    "yield_halfwidth": 0.002,
    "quantile_rtol": 0.01,
}


def block_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))


def block_sizes(samples: int) -> list[int]:
    full, rest = divmod(samples, BLOCK_SIZE)
    return [BLOCK_SIZE] * full + ([rest] if rest else [])


@dataclass
class BlockStats:
    """Mergeable statistics of a run of machines.

    Attributes
    ----------
    n, within : int
        Machines, and machines within budget in both directions.
    hist : ndarray, shape (2, HIST_BINS), or a sparse pair per direction
        Counts of each machine's worst |error| over the field, x and y pixels;
        a single block carries only its nonzero bins, ``(indices, counts)``.
    max : ndarray, shape (2,)
    moments : Moments
        Per field point and direction, values of shape (m, 2) in pixels.
    """

    n: int
    within: int
    hist: np.ndarray
    max: np.ndarray
    moments: Moments

    def dense_hist(self) -> np.ndarray:
        if isinstance(self.hist, np.ndarray):
            return self.hist
        dense = np.zeros((2, HIST_BINS), dtype=np.int64)
        for d, (idx, counts) in enumerate(self.hist):
            dense[d, idx] = counts
        return dense

    def merge(self, other: BlockStats) -> BlockStats:
        return BlockStats(
            self.n + other.n,
            self.within + other.within,
            self.dense_hist() + other.dense_hist(),
            np.maximum(self.max, other.max),
            self.moments.merge(other.moments),
        )


def pixel_errors(study, machines):
    """Image errors ``(2, n, m)`` in pixels of sampled machines over the field."""
    ex, ey = study.model.image_error(machines.errors, study.field_mm, machines.rail)
    return np.stack(study.camera.to_pixels(ex, ey))


def simulate_block(study, space: InputSpace, seed: int, index: int, size: int) -> BlockStats:
    """Statistics of block ``index`` (``size`` machines) of the run seeded ``seed``."""
    u = block_rng(seed, index).random((size, space.dimension))
    err = pixel_errors(study, space.map(u))
    worst = np.abs(err).max(axis=2)  # (2, n)
    budget = np.array([study.budget.x_px, study.budget.y_px])
    within = np.all(worst <= budget[:, None], axis=0)
    return BlockStats(
        size,
        int(within.sum()),
        tuple(_sparse(histogram(w)) for w in worst),
        worst.max(axis=1),
        Moments.of(np.moveaxis(err, 0, -1)),
    )


def _sparse(counts):
    idx = np.flatnonzero(counts)
    return idx, counts[idx]


def block_task(study, seed, index, size) -> BlockStats:
    """One block, as a backend runs it (the input space is built once per process)."""
    return simulate_block(study, space_for(study), seed, index, size)


def run_blocks(study, seed, first: int, sizes, show=False, total=None, backend=None) -> BlockStats:
    """Blocks ``first, first + 1, ...`` of the given sizes, folded in block order.

    Parameters
    ----------
    total : BlockStats, optional
        Statistics of blocks ``0 .. first - 1`` to continue the fold from.
    backend : LocalBackend or DaskBackend, optional
        Where the blocks are computed (default: this machine's cores). Results
        come back in block order and are folded in that order, so every backend,
        worker count and schedule gives the same bits.
    """
    backend = LocalBackend() if backend is None else backend
    jobs = [(seed, first + k, size) for k, size in enumerate(sizes)]
    for block in progress(backend.map(block_task, study, jobs), "simulating", show, len(jobs)):
        total = block if total is None else total.merge(block)
    if isinstance(total.hist, tuple):  # a single block
        total = BlockStats(total.n, total.within, total.dense_hist(), total.max, total.moments)
    return total


def simulate(study, samples=10_000, seed: int = 0, show_progress=False, workers=None, backend=None):
    """Monte Carlo run of ``samples`` machines (an int, or ``"auto"``).

    ``"auto"`` keeps doubling the run until the yield interval's half-width is
    below ``AUTO["yield_halfwidth"]`` and the 99.73 % quantile of the worst error
    changed by less than ``AUTO["quantile_rtol"]`` (relative) in both directions.

    ``backend`` (default: a LocalBackend with ``workers`` threads) decides where
    the blocks run; the numbers do not depend on it.

    Returns
    -------
    SimulationResult
    """
    from tolalloc.analysis.results import SimulationResult

    backend = LocalBackend(workers) if backend is None else backend
    if space_for(study).dimension == 0:
        raise TolallocError("the study has no tolerances to vary", str(study.path), "[tolerances]")
    if samples == "auto":
        return _simulate_auto(study, seed, show_progress, backend)
    if isinstance(samples, bool) or not isinstance(samples, int | np.integer) or samples <= 0:
        raise TolallocError(f"expected a positive number of samples, got {samples!r}")
    stats = run_blocks(study, seed, 0, block_sizes(int(samples)), show_progress, backend=backend)
    return SimulationResult(study, seed, stats)


def _simulate_auto(study, seed, show_progress, backend):
    from tolalloc.analysis.results import SimulationResult

    stats = run_blocks(study, seed, 0, block_sizes(AUTO["start"]), show_progress, backend=backend)
    result = SimulationResult(study, seed, stats, auto=True)
    while stats.n < AUTO["max"]:
        # Doubling keeps every block full, so the fold continues exactly as a
        # fixed-size run of the same length would.
        first = stats.n // BLOCK_SIZE
        stats = run_blocks(study, seed, first, block_sizes(stats.n), show_progress, stats, backend)
        previous, result = result, SimulationResult(study, seed, stats, auto=True)
        lo, hi = result.yield_ci
        changes = [
            abs(result.quantiles[d]["p99_73"] - previous.quantiles[d]["p99_73"])
            / max(result.quantiles[d]["p99_73"], 1e-300)
            for d in "xy"
        ]
        if (hi - lo) / 2 <= AUTO["yield_halfwidth"] and max(changes) <= AUTO["quantile_rtol"]:
            break
    return result
