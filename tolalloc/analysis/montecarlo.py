"""The Monte Carlo engine: machines drawn within their bands, pushed through the
exact model, reduced to yield and pixel-error statistics block by block.

Samples come in blocks of :data:`BLOCK_SIZE`; block ``b`` draws from a generator
seeded by ``SeedSequence(seed, spawn_key=(b,))`` (the ``b``-th child of
``SeedSequence(seed).spawn``), and block statistics are merged in block order,
so the numbers never depend on how blocks are scheduled or grouped.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from tolalloc import arguments
from tolalloc.analysis import calibration
from tolalloc.analysis.backends import LocalBackend, check_backend
from tolalloc.analysis.sampling import InputSpace, Machines, space_for
from tolalloc.analysis.stacks import calibrated_stacks, stacks
from tolalloc.analysis.streaming import HIST_BINS, Moments, histogram
from tolalloc.errors import StudyError

if TYPE_CHECKING:
    from tolalloc.analysis.backends import DaskBackend
    from tolalloc.analysis.results import SimulationResult
    from tolalloc.study.loader import Study

#: ``progress(done, total)``: machines simulated so far and planned in this run.
Progress = Callable[[int, int], None]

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
        Machines, and machines within every budget that is set.
    hist : ndarray, shape (D, HIST_BINS), or a sparse pair per row
        Counts of each machine's worst |error| over the field, x and y pixels,
        and (``D = 3``, studies with measurands) over the measured lengths, um;
        a single block carries only its nonzero bins, ``(indices, counts)``.
    max : ndarray, shape (D,)
    moments : Moments
        Per field point and direction, values of shape (m, 2) in pixels.
    lengths : Moments or None
        Per measurand, the change of its length, values of shape (k,), um.
    """

    n: int
    within: int
    hist: np.ndarray
    max: np.ndarray
    moments: Moments
    lengths: Moments | None = None

    def dense_hist(self) -> np.ndarray:
        if isinstance(self.hist, np.ndarray):
            return self.hist
        dense = np.zeros((len(self.hist), HIST_BINS), dtype=np.int64)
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
            None if self.lengths is None else self.lengths.merge(other.lengths),
        )


def pixel_errors(study: Study, machines: Machines) -> np.ndarray:
    """Image errors ``(2, n, m)`` in pixels of sampled machines over the field."""
    ex, ey = study.model.image_error(machines.errors, study.field_mm, machines.rail)
    return np.stack(study.camera.to_pixels(ex, ey))


def simulate_block(study: Study, space: InputSpace, seed: int, index: int, size: int) -> BlockStats:
    """Statistics of block ``index`` (``size`` machines) of the run seeded ``seed``.

    A calibrated study (:func:`~tolalloc.analysis.calibration.is_calibrated`)
    judges the residual after calibration, and its measured lengths; drift and
    target noise come from the block's generator after the machines' draws.
    """
    rng = block_rng(seed, index)
    machines = space.map(rng.random((size, space.dimension)))
    lengths = None
    if calibration.is_calibrated(study.calibration):
        err, lengths = calibration.inspection_errors(study, machines, rng)
        if not lengths.shape[1]:
            lengths = None
    else:
        err = pixel_errors(study, machines)
    worst = np.abs(err).max(axis=2)  # (2, n)
    budget = np.array([study.budget.x_px, study.budget.y_px])
    within = np.all(worst <= budget[:, None], axis=0)
    if lengths is not None:
        worst = np.vstack([worst, np.abs(lengths).max(axis=1)])
        within &= worst[2] <= study.budget.length_um
    return BlockStats(
        size,
        int(within.sum()),
        tuple(_sparse(histogram(w)) for w in worst),
        worst.max(axis=1),
        Moments.of(np.moveaxis(err, 0, -1)),
        None if lengths is None else Moments.of(lengths),
    )


def _sparse(counts):
    idx = np.flatnonzero(counts)
    return idx, counts[idx]


def block_task(study: Study, seed: int, index: int, size: int) -> BlockStats:
    """One block, as a backend runs it (the input space is built once per process)."""
    return simulate_block(study, space_for(study), seed, index, size)


def run_blocks(
    study: Study,
    seed: int,
    first: int,
    sizes: Sequence[int],
    progress: Progress | None = None,
    total: BlockStats | None = None,
    backend: LocalBackend | DaskBackend | None = None,
) -> BlockStats:
    """Blocks ``first, first + 1, ...`` of the given sizes, folded in block order.

    Parameters
    ----------
    study : Study
    seed : int
        The run's seed; block ``b`` draws from ``SeedSequence(seed, spawn_key=(b,))``.
    first : int
        Index of the first block.
    sizes : sequence of int
        Machines in each block.
    progress : callable, optional
        ``progress(done, planned)`` after each block, in machines, counting the
        blocks of ``total`` too.
    total : BlockStats, optional
        Statistics of blocks ``0 .. first - 1`` to continue the fold from.
    backend : LocalBackend or DaskBackend, optional
        Where the blocks are computed (default: this machine's cores). Results
        come back in block order and are folded in that order, so every backend,
        worker count and schedule gives the same bits.

    Returns
    -------
    BlockStats
        Of blocks ``0 .. first + len(sizes) - 1`` when ``total`` is given.
    """
    backend = LocalBackend() if backend is None else backend
    jobs = [(seed, first + k, size) for k, size in enumerate(sizes)]
    done = 0 if total is None else total.n
    planned = done + int(sum(sizes))
    for block in backend.map(block_task, study, jobs):
        total = block if total is None else total.merge(block)
        done += block.n
        if progress is not None:
            progress(done, planned)
    if isinstance(total.hist, tuple):  # a single block
        total = BlockStats(
            total.n, total.within, total.dense_hist(), total.max, total.moments, total.lengths
        )
    return total


def simulate(
    study: Study,
    samples: int | Literal["auto"] = 10_000,
    seed: int = 0,
    progress: Progress | None = None,
    workers: int | None = None,
    backend: LocalBackend | DaskBackend | None = None,
) -> SimulationResult:
    """Monte Carlo run: machines drawn within their bands, yield against the budget.

    Parameters
    ----------
    study : Study
        The loaded study (:func:`tolalloc.load_study`).
    samples : int or "auto"
        Machines to draw (>= 1), or ``"auto"``: keep doubling the run (from
        ``AUTO["start"]``) until the yield interval's half-width is below
        ``AUTO["yield_halfwidth"]`` and the 99.73 % quantile of the worst error
        changed by less than ``AUTO["quantile_rtol"]`` (relative) in both directions.
    seed : int
        Random seed (>= 0): the same seed gives the same bits on every backend,
        worker count and schedule.
    progress : callable, optional
        Called as ``progress(done, planned)`` (machines) after each block; the CLI
        draws its bar with it. With ``"auto"`` the planned count grows as the run doubles.
    workers : int, optional
        Threads of the default LocalBackend (default: the machine's cores).
    backend : LocalBackend or DaskBackend, optional
        Where the blocks run (default: a LocalBackend with ``workers`` threads);
        the numbers do not depend on it.

    Returns
    -------
    SimulationResult
        Yield with its Wilson interval, quantiles of the worst error over the
        field (px), per-point mean and spread, and the first-order stacks.

    Raises
    ------
    ParameterError
        An argument out of range (named by the error's ``parameter``).
    StudyError
        The study has no tolerance to vary.
    """
    from tolalloc.analysis.results import SimulationResult

    arguments.study(study)
    if not (isinstance(samples, str) and samples == "auto"):
        samples = arguments.sample_count("samples", samples)
    seed = arguments.seed("seed", seed)
    progress = arguments.callback("progress", progress)
    backend = LocalBackend(workers) if backend is None else check_backend(backend)
    if space_for(study).dimension == 0:
        raise StudyError("the study has no tolerances to vary", str(study.path), "[tolerances]")
    first_order = _first_order(study)
    if samples == "auto":
        return _simulate_auto(study, seed, progress, backend, first_order)
    stats = run_blocks(study, seed, 0, block_sizes(samples), progress, backend=backend)
    return SimulationResult(study, seed, stats, first_order)


def _first_order(study: Study) -> dict:
    """The first-order stacks at their worst field point (x, y px), and per measurand (um)."""
    if not calibration.is_calibrated(study.calibration):
        return {k: v.max(axis=1) for k, v in stacks(study).items()}
    out = calibrated_stacks(study)
    lengths = out.pop("length_rss_um")
    return {k: v.max(axis=1) for k, v in out.items()} | {"length_rss_um": lengths}


def _simulate_auto(study, seed, progress, backend, first_order):
    from tolalloc.analysis.results import SimulationResult

    stats = run_blocks(study, seed, 0, block_sizes(AUTO["start"]), progress, backend=backend)
    result = SimulationResult(study, seed, stats, first_order, auto=True)
    while stats.n < AUTO["max"]:
        # Doubling keeps every block full, so the fold continues exactly as a
        # fixed-size run of the same length would.
        first = stats.n // BLOCK_SIZE
        stats = run_blocks(study, seed, first, block_sizes(stats.n), progress, stats, backend)
        previous, result = result, SimulationResult(study, seed, stats, first_order, auto=True)
        lo, hi = result.yield_ci
        changes = [
            abs(result.quantiles[d]["p99_73"] - previous.quantiles[d]["p99_73"])
            / max(result.quantiles[d]["p99_73"], 1e-300)
            for d in "xy"
        ]
        if (hi - lo) / 2 <= AUTO["yield_halfwidth"] and max(changes) <= AUTO["quantile_rtol"]:
            break
    return result
