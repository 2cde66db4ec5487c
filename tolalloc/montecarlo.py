"""The Monte Carlo engine: machines drawn within their bands, pushed through the
exact model, reduced to yield and pixel-error statistics block by block.

Samples come in blocks of :data:`BLOCK_SIZE`; block ``b`` draws from a generator
seeded by ``SeedSequence(seed, spawn_key=(b,))`` (the ``b``-th child of
``SeedSequence(seed).spawn``), and block statistics are merged in block order,
so the numbers never depend on how blocks are scheduled or grouped.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .errors import TolallocError
from .progress import progress
from .sampling import InputSpace
from .streaming import Moments, histogram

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
    hist : ndarray, shape (2, HIST_BINS)
        Counts of each machine's worst |error| over the field, x and y pixels.
    max : ndarray, shape (2,)
    moments : Moments
        Per field point and direction, values of shape (m, 2) in pixels.
    """

    n: int
    within: int
    hist: np.ndarray
    max: np.ndarray
    moments: Moments

    def merge(self, other: BlockStats) -> BlockStats:
        return BlockStats(
            self.n + other.n,
            self.within + other.within,
            self.hist + other.hist,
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
        np.stack([histogram(worst[0]), histogram(worst[1])]),
        worst.max(axis=1),
        Moments.of(np.moveaxis(err, 0, -1)),
    )


def default_workers() -> int:
    return os.cpu_count() or 1


def run_blocks(study, seed, first: int, sizes, show=False, space=None, total=None, workers=None):
    """Blocks ``first, first + 1, ...`` of the given sizes, folded in block order.

    Parameters
    ----------
    total : BlockStats, optional
        Statistics of blocks ``0 .. first - 1`` to continue the fold from.
    workers : int, optional
        Threads computing blocks concurrently (numpy releases the GIL in its
        kernels); default all cores. The fold is always in block order, so the result is the same
        bits whatever the number of workers.
    """
    space = InputSpace(study) if space is None else space
    workers = default_workers() if workers is None else workers
    jobs = [(first + k, size) for k, size in enumerate(sizes)]

    def one(job):
        return simulate_block(study, space, seed, *job)

    if workers <= 1:
        blocks = map(one, jobs)
    else:
        pool = ThreadPoolExecutor(workers)
        blocks = pool.map(one, jobs)  # yields in submission order
    try:
        for block in progress(blocks, "simulating", show, len(jobs)):
            total = block if total is None else total.merge(block)
    finally:
        if workers > 1:
            pool.shutdown(cancel_futures=True)
    return total


def simulate(study, samples=10_000, seed: int = 0, show_progress=False, workers=None):
    """Monte Carlo run of ``samples`` machines (an int, or ``"auto"``).

    ``"auto"`` keeps doubling the run until the yield interval's half-width is
    below ``AUTO["yield_halfwidth"]`` and the 99.73 % quantile of the worst error
    changed by less than ``AUTO["quantile_rtol"]`` (relative) in both directions.

    Returns
    -------
    SimulationResult
    """
    from .results import SimulationResult

    if InputSpace(study).dimension == 0:
        raise TolallocError("the study has no tolerances to vary", str(study.path), "[tolerances]")
    if samples == "auto":
        return _simulate_auto(study, seed, show_progress, workers)
    if isinstance(samples, bool) or not isinstance(samples, int | np.integer) or samples <= 0:
        raise TolallocError(f"expected a positive number of samples, got {samples!r}")
    stats = run_blocks(study, seed, 0, block_sizes(int(samples)), show_progress, workers=workers)
    return SimulationResult(study, seed, stats)


def _simulate_auto(study, seed, show_progress, workers):
    from .results import SimulationResult

    space = InputSpace(study)
    stats = run_blocks(
        study, seed, 0, block_sizes(AUTO["start"]), show_progress, space, None, workers
    )
    result = SimulationResult(study, seed, stats, auto=True)
    while stats.n < AUTO["max"]:
        # Doubling keeps every block full, so the fold continues exactly as a
        # fixed-size run of the same length would.
        stats = run_blocks(
            study,
            seed,
            stats.n // BLOCK_SIZE,
            block_sizes(stats.n),
            show_progress,
            space,
            stats,
            workers,
        )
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
