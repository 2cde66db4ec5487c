"""The Monte Carlo engine: machines drawn within their bands, pushed through the
exact model, reduced to yield and pixel-error statistics block by block.

Samples come in blocks of :data:`BLOCK_SIZE`; block ``b`` draws from a generator
seeded by ``SeedSequence(seed, spawn_key=(b,))`` (the ``b``-th child of
``SeedSequence(seed).spawn``), and block statistics are merged in block order,
so the numbers never depend on how blocks are scheduled or grouped.

Memory is bounded in the field points too: a block of machines is pushed through
the model a run of field points at a time (:func:`points_per_block`, from the
run's ``max_memory``). Every statistic is per point (moments) or a maximum over
points (worst error), and the random numbers belong to the block of machines, so
the size of the runs of points changes no bit.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from tolalloc import arguments
from tolalloc.analysis import calibration
from tolalloc.analysis.backends import LocalBackend, check_backend
from tolalloc.analysis.sampling import InputSpace, Machines, space_for
from tolalloc.analysis.stacks import calibrated_stacks, stacks, target_bytes
from tolalloc.analysis.streaming import HIST_BINS, Moments, block_points, histogram, point_slices
from tolalloc.errors import ParameterError, StudyError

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


#: Working memory of a block per machine and field point, bytes: the model's
#: outputs and temporaries, the pixels, |error| and the moments' deviations
#: (measured: about 48 raw, 33 calibrated; twice that).
WORK_BYTES = {"raw": 96, "calibrated": 96}
#: Memory a run keeps per field point, bytes: the moments of each block in flight
#: (4 floats, and the runs' parts while they are joined), and for the whole run the
#: field, the fold's moments and temporaries, and the first-order stacks.
KEPT_BYTES = {"per_block": 64, "fixed": 192}
#: The interpreter, numpy, numba's kernels and a study: what a run takes before
#: its first block (measured: about 250 MiB).
BASE_BYTES = 320 * 2**20


def points_per_block(
    study: Study,
    max_memory: int | str | None = None,
    concurrent: int = 1,
    machines: int = BLOCK_SIZE,
) -> int:
    """Field points per run of a block of machines, to stay within ``max_memory``.

    Parameters
    ----------
    study : Study
    max_memory : int or str, optional
        Bytes, or a size such as ``"2G"`` (:func:`tolalloc.arguments.memory`);
        default a quarter of this machine's memory.
    concurrent : int
        Blocks computed at once in this process (a LocalBackend's threads).
    machines : int
        Machines per block.

    Returns
    -------
    int
        Between 1 and the field's ``m`` points.

    Raises
    ------
    ParameterError
        (``max_memory``) Even the smallest run of points would exceed the limit:
        the message gives the memory needed and the limit. (``workers``) It would
        not with one block at a time.
    """
    limit = arguments.memory("max_memory", max_memory)
    m = len(study.field_mm)
    what = "a Monte Carlo run"
    if calibration.is_calibrated(study.calibration) and study.calibration.n_parameters:
        what = f"a calibrated Monte Carlo run (target of {len(study.calibration.target_mm)} points)"

    def fit(blocks):
        return block_points(m, limit, *_run_bytes(study, blocks, machines), what)

    try:
        return fit(concurrent)
    except ParameterError as exc:
        if concurrent == 1:
            raise
        try:
            fit(1)
        except ParameterError:
            raise exc from None
        raise ParameterError(  # one block at a time would fit: the workers are the cause
            "workers",
            f"{concurrent} blocks at once (a block per worker): {exc.detail}; use fewer "
            "workers or a larger memory limit",
        ) from None


def _run_bytes(study: Study, blocks: int, machines: int) -> tuple[float, float, float]:
    """Bytes per point of a run (its working memory), kept per point for the whole
    computation, and before any point: :func:`~tolalloc.analysis.streaming.block_points`'
    ``work, kept, base`` for ``blocks`` blocks of ``machines`` at once."""
    calibrated = calibration.is_calibrated(study.calibration)
    kept = KEPT_BYTES["per_block"] * (2 * blocks + 1) + KEPT_BYTES["fixed"]
    kept += _correction_bytes(study) if calibrated else 0
    work = WORK_BYTES["calibrated" if calibrated else "raw"] * machines * blocks
    base = BASE_BYTES + (target_bytes(study) if calibrated else 0)
    return work, kept, base


def memory_for(study: Study, points: int, blocks: int = 1, machines: int = BLOCK_SIZE) -> int:
    """The least ``max_memory`` (bytes) for runs of ``points`` field points at once: what a
    message that refuses a limit gives as enough (:func:`points_per_block` then allows them)."""
    work, kept, base = _run_bytes(study, blocks, machines)
    return int(math.ceil(base + len(study.field_mm) * kept + points * work))


def _correction_bytes(study) -> int:
    """Per field point, the calibration's correction (its ``apply`` rows and geometry)."""
    return 16 * int(study.calibration.n_parameters) + 64


def pixel_errors(study: Study, machines: Machines, points: np.ndarray | None = None) -> np.ndarray:
    """Image errors ``(2, n, m)`` in pixels of sampled machines at ``points``
    (object mm, shape (m, 2); default the study's field)."""
    points = study.field_mm if points is None else points
    return study.model.pixel_error(machines.errors, points, machines.rail)


def simulate_block(
    study: Study,
    space: InputSpace,
    seed: int,
    index: int,
    size: int,
    points: int | None = None,
) -> BlockStats:
    """Statistics of block ``index`` (``size`` machines) of the run seeded ``seed``.

    The machines go through the model ``points`` field points at a time (default
    all at once); the numbers do not depend on it. A calibrated study
    (:func:`~tolalloc.analysis.calibration.is_calibrated`) judges the residual
    after calibration, and its measured lengths; drift and target noise come
    from the block's generator after the machines' draws.
    """
    rng = block_rng(seed, index)
    machines = space.map(rng.random((size, space.dimension)))
    m = len(study.field_mm)
    slices = point_slices(m, m if points is None else points)
    lengths = None
    if calibration.is_calibrated(study.calibration):
        parts, lengths = _calibrated_parts(study, machines, rng, slices)
        if not lengths.shape[1]:
            lengths = None
    else:
        parts = (pixel_errors(study, machines, study.field_mm[s]) for s in slices)
    worst, moments = _fold_points(parts)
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
        moments,
        None if lengths is None else Moments.of(lengths),
    )


def _fold_points(parts) -> tuple[np.ndarray, Moments]:
    """Each machine's worst |error| (2, n) and per-point moments over runs of points."""
    from tolalloc.analysis.folding import fold  # numba: only once a block runs

    worst, means, m2s = None, [], []
    for err in parts:  # (2, n, b)
        w, mean, m2 = fold(err)
        worst = w if worst is None else np.maximum(worst, w)
        means.append(mean)
        m2s.append(m2)
        del err
    n = worst.shape[1]
    return worst, Moments(n, np.concatenate(means), np.concatenate(m2s))


def _calibrated_parts(study: Study, machines: Machines, rng, slices):
    """:func:`~tolalloc.analysis.calibration.inspection_errors`, a run of field points at a time.

    Draws the drift and the target noise's share of each fit from ``rng`` in its
    order (:meth:`~tolalloc.analysis.calibration.Correction.draw_fit_noise`), fits every
    machine once, then yields the residual pixels (2, n, b) of each run; the
    correction is summed parameter by parameter, so that no run's size changes a
    bit. Returns ``(runs, lengths_um)``, lengths (n, k) as inspection_errors.
    """
    from tolalloc.analysis.folding import subtract_correction  # numba: only once a block runs

    cal, model = study.calibration, study.model
    fit = calibration.correction_for(study, cal)
    n, mf = len(machines.errors), len(study.field_mm)
    drift = None
    if cal.drift:
        drift = calibration.drift_errors(study, cal, rng.random((n, len(cal.drift))))
    fit_noise = fit.draw_fit_noise(calibration.noise_sigma(cal, study.camera), rng, n)
    judged = machines.errors if drift is None else machines.errors + drift
    theta = None
    if fit.fitted:
        e_T = model.image_error_array(machines.errors, fit.target.points, machines.rail)
        # One fit a machine, (n, p), by einsum rather than BLAS: OpenBLAS's threads spin
        # for a while after a product and take a core from the profile kernel's threads
        # that follow (its target call 10 -> 18 ms a block on two cores).
        theta = np.einsum("dnt,pdt->np", e_T, fit.solve.reshape(len(fit.solve), 2, -1))
        if fit_noise is not None:
            theta += fit_noise
    apply = fit.apply.reshape(2, len(fit.judged.points), -1)

    def residual(rows):
        e = model.image_error_array(judged, fit.judged.points[rows], machines.rail)
        return e if theta is None else subtract_correction(e, theta, apply[:, rows])

    # The lengths' ends go through the model with the first run (one call less a
    # block; each point's errors are the same bits whatever points it is called with).
    b = len(range(mf)[slices[0]])
    first = residual(np.r_[np.arange(mf)[slices[0]], np.arange(mf, len(fit.judged.points))])
    lengths = np.zeros((n, 0))
    if cal.measurands:
        ends = calibration.split_geometry(fit.judged, mf)
        lengths = 1e3 * calibration.length_errors(model, cal, ends, first[:, :, b:])
    held = [calibration.to_pixels(study, first[:, :, :b])]
    del first

    def runs():
        yield held.pop()  # not kept while the later runs are computed
        for s in slices[1:]:
            yield calibration.to_pixels(study, residual(s))

    return runs(), lengths


def _sparse(counts):
    idx = np.flatnonzero(counts)
    return idx, counts[idx]


def block_task(
    study: Study, seed: int, index: int, size: int, points: int | None = None
) -> BlockStats:
    """One block, as a backend runs it (the input space is built once per process).

    ``points`` field points at a time; default as many as this machine's
    default memory limit allows with a block on every core.
    """
    if points is None:
        points = points_per_block(study, None, os.cpu_count() or 1, size)
    return simulate_block(study, space_for(study), seed, index, size, points)


def run_blocks(
    study: Study,
    seed: int,
    first: int,
    sizes: Sequence[int],
    progress: Progress | None = None,
    total: BlockStats | None = None,
    backend: LocalBackend | DaskBackend | None = None,
    points: int | None = None,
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
    points : int, optional
        Field points per run of a block (:func:`points_per_block`; default that
        of the default memory limit); no bit depends on it.

    Returns
    -------
    BlockStats
        Of blocks ``0 .. first + len(sizes) - 1`` when ``total`` is given.
    """
    backend = LocalBackend() if backend is None else backend
    jobs = [(seed, first + k, size, points) for k, size in enumerate(sizes)]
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
    max_memory: int | str | None = None,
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
    max_memory : int or str, optional
        Memory limit of the run, bytes or a size such as ``"2G"`` (default a
        quarter of this machine's memory): it sets how many field points a block
        of machines is computed at at once, and changes no bit.

    Returns
    -------
    SimulationResult
        Yield with its Wilson interval, quantiles of the worst error over the
        field (px), per-point mean and spread, and the first-order stacks.

    Raises
    ------
    ParameterError
        An argument out of range (named by the error's ``parameter``), or a
        field too large for ``max_memory`` (the message gives both sizes).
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
    limit = arguments.memory("max_memory", max_memory)
    points = points_per_block(study, limit, concurrent_blocks(backend))  # before any block
    first_order = _first_order(study, limit)
    if samples == "auto":
        return _simulate_auto(study, seed, progress, backend, first_order, points)
    stats = run_blocks(
        study, seed, 0, block_sizes(samples), progress, backend=backend, points=points
    )
    return SimulationResult(study, seed, stats, first_order)


def concurrent_blocks(backend) -> int:
    """Blocks a backend computes at once in one process (a Dask worker: one)."""
    if getattr(backend, "name", "local") != "local":
        return 1
    return max(1, int(getattr(backend, "workers", 1)))


def _first_order(study: Study, max_memory: int | None = None) -> dict:
    """The first-order stacks at their worst field point (x, y px), and per measurand (um)."""
    if not calibration.is_calibrated(study.calibration):
        return {k: v.max(axis=1) for k, v in stacks(study, max_memory=max_memory).items()}
    out = calibrated_stacks(study, max_memory=max_memory)
    lengths = out.pop("length_rss_um")
    cal = study.calibration
    if cal.model == "none" and not cal.drift:
        # Nothing fitted and nothing added (measurands alone, or --calibration none): the
        # image's stacks are the raw ones, same bits, not the profile-term expansion's.
        out = stacks(study, max_memory=max_memory)
    return {k: v.max(axis=1) for k, v in out.items()} | {"length_rss_um": lengths}


def _simulate_auto(study, seed, progress, backend, first_order, points):
    from tolalloc.analysis.results import SimulationResult

    stats = run_blocks(
        study, seed, 0, block_sizes(AUTO["start"]), progress, backend=backend, points=points
    )
    result = SimulationResult(study, seed, stats, first_order, auto=True)
    while stats.n < AUTO["max"]:
        # Doubling keeps every block full, so the fold continues exactly as a
        # fixed-size run of the same length would.
        first = stats.n // BLOCK_SIZE
        stats = run_blocks(
            study, seed, first, block_sizes(stats.n), progress, stats, backend, points
        )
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
