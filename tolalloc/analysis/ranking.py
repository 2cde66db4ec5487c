"""Global sensitivity: Sobol indices over the tolerance bands, with SALib.

SALib's Sobol sampler gives points in the unit hypercube; they go through the
same :class:`~tolalloc.analysis.sampling.InputSpace` as the Monte Carlo draws, so the
model sees exactly the study's distributions and rail profiles. A profile's
several random coefficients form one SALib group named after its source.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Literal

import numpy as np
import pandas as pd
from SALib.analyze import sobol as salib_analyze
from SALib.sample import sobol as salib_sample

from tolalloc import arguments
from tolalloc.analysis import calibration
from tolalloc.analysis.backends import LocalBackend, check_backend
from tolalloc.analysis.montecarlo import (
    BLOCK_SIZE,
    concurrent_blocks,
    memory_for,
    pixel_errors,
    points_per_block,
)
from tolalloc.analysis.sampling import InputSpace, space_for
from tolalloc.analysis.streaming import point_slices
from tolalloc.arguments import format_bytes
from tolalloc.errors import ParameterError, StudyError, TolallocError
from tolalloc.jsonable import records

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from tolalloc.analysis.backends import DaskBackend
    from tolalloc.study.loader import Study

OUTPUTS = {
    "x": "worst |x error| over the field, px",
    "y": "worst |y error| over the field, px",
    "combined": "worst over the field of max(|x error| / budget x, |y error| / budget y)",
}
POINT_OUTPUTS = {"x": "x error at the point, px", "y": "y error at the point, px"}
RESAMPLES = 100
CONF_LEVEL = 0.95
#: The most model evaluations (machines times field points) a ranking may take:
#: about half an hour at the paper machine's 5 million a second.
MAX_EVALUATIONS = 10**10


def check_power_of_two(n, parameter: str) -> int:
    """``n`` as an int if it is a power of two >= 2, else a ParameterError naming ``parameter``."""
    return arguments.power_of_two(parameter, n)


def sobol_indices(
    names: Sequence[str],
    groups: Sequence[str] | None,
    model: Callable[[np.ndarray], dict],
    n: int,
    seed: int = 0,
    second_order: bool = False,
) -> tuple[dict, dict]:
    """Sobol indices of ``model`` over the unit hypercube (SALib sample and analyze).

    Parameters
    ----------
    names : list of str
        One per input dimension.
    groups : list of str or None
        The group of each input (indices are per group), or None.
    model : callable
        ``model(u)`` maps unit samples (k, D) to a dict of outputs, each (k,).
    n : int
        SALib's base sample size N, a power of two.
    seed : int
        Seed of the Sobol sequence's scrambling and of the bootstrap.
    second_order : bool
        Also the second-order indices (the model runs N (2D + 2) points, not N (D + 2)).

    Returns
    -------
    indices : dict
        Per output that varies, SALib's result dict (``S1``, ``S1_conf``, ``ST``,
        ``ST_conf`` and, with ``second_order``, ``S2``, ``S2_conf``) and ``names``;
        an output constant over the samples has no indices and is left out.
    timing : dict
        Seconds spent sampling, evaluating the model and analysing.
    """
    n = check_power_of_two(n, "n")
    problem = {"num_vars": len(names), "names": list(names), "bounds": [[0.0, 1.0]] * len(names)}
    if groups is not None and len(set(groups)) < len(groups):
        problem["groups"] = list(groups)
    t0 = time.perf_counter()
    u = salib_sample.sample(problem, n, calc_second_order=second_order, seed=seed)
    t1 = time.perf_counter()
    outputs = model(u)
    t2 = time.perf_counter()
    # SALib's bootstrap treats a seed of 0 as "unseeded": derive a nonzero one.
    boot_seed = int(np.random.SeedSequence(seed).generate_state(1)[0]) + 1
    result = {}
    if not any(_varies(y) for y in outputs.values()):
        raise TolallocError("no output varies over the bands; nothing to rank")
    for key, y in outputs.items():
        if not _varies(y):  # constant (a study whose errors move the image one way only)
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            r = salib_analyze.analyze(
                problem,
                y,
                calc_second_order=second_order,
                num_resamples=RESAMPLES,
                conf_level=CONF_LEVEL,
                seed=boot_seed,
            )
        result[key] = dict(r) | {"names": problem.get("groups") and _unique(groups) or list(names)}
    t3 = time.perf_counter()
    return result, {"sample_s": t1 - t0, "model_s": t2 - t1, "analyze_s": t3 - t2}


#: An output (px) whose spread over the bands is at most this is constant: what is left is
#: rounding, such as a direction a calibration removes exactly (1e-13 px) or a fixed error
#: (whose variance is rounding, not zero); SALib would rank that noise.
CONSTANT_PX = 1e-9


def _varies(y) -> bool:
    return bool(np.ptp(y) > CONSTANT_PX)


def _unique(items):
    return list(dict.fromkeys(items))


def model_task(
    study: Study, point_index: int | None, u: np.ndarray, points: int | None = None
) -> np.ndarray:
    """Outputs (k, n_outputs) of unit samples ``u``, as a backend runs it.

    A calibrated study's outputs are its residual after calibration, with the
    target noise and drift at zero (they are not factors of the ranking), and
    ``combined`` is the worst ratio to every budget that is set, measured
    lengths included. A raw study's field is taken ``points`` points at a time
    (default all); the maxima do not depend on it.
    """
    machines = space_for(study).map(u)
    lengths = None
    if calibration.is_calibrated(study.calibration):
        err, lengths = _calibrated_outputs(study, machines)
    elif point_index is not None:
        err = pixel_errors(study, machines, study.field_mm[point_index : point_index + 1])
        return np.stack([err[0, :, 0], err[1, :, 0]])
    else:
        return _raw_outputs(study, machines, points)
    if point_index is not None:
        return np.stack([err[0, :, point_index], err[1, :, point_index]])
    budget = np.array([study.budget.x_px, study.budget.y_px])
    worst = np.abs(err).max(axis=2)
    combined = (np.abs(err) / budget[:, None, None]).max(axis=(0, 2))
    if lengths is not None and lengths.shape[1]:
        combined = np.maximum(combined, np.abs(lengths).max(axis=1) / study.budget.length_um)
    return np.vstack([worst, combined[None]])


def _raw_outputs(study: Study, machines, points: int | None) -> np.ndarray:
    """Worst |x|, |y| and combined ratio (3, k) over the field, a run of points at a time."""
    m = len(study.field_mm)
    budget = np.array([study.budget.x_px, study.budget.y_px])
    out = None
    for rows in point_slices(m, m if points is None else points):
        err = np.abs(pixel_errors(study, machines, study.field_mm[rows]))  # (2, k, b)
        part = np.vstack([err.max(axis=2), (err / budget[:, None, None]).max(axis=(0, 2))[None]])
        out = part if out is None else np.maximum(out, part)
    return out


def check_size(
    study: Study, evaluations: int, max_memory: int | str | None = None, concurrent: int = 1
) -> int:
    """Field points per run of a ranking, or a ParameterError if it cannot be done.

    Refused, before any model run: more than :data:`MAX_EVALUATIONS` machine-points
    (too long), or a calibrated study whose outputs at every field point do not
    fit ``max_memory`` for one block (the residual is fitted over the whole field).

    Parameters
    ----------
    study : Study
    evaluations : int
        Machines the ranking runs.
    max_memory : int or str, optional
        Bytes or a size such as ``"2G"``.
    concurrent : int
        Blocks computed at once.

    Returns
    -------
    int
        Points per run (:func:`~tolalloc.analysis.montecarlo.points_per_block`).
    """
    m = len(study.field_mm)
    if evaluations * m > MAX_EVALUATIONS:
        raise ParameterError(
            "samples",
            f"{evaluations} machines over {m} field points are {evaluations * m:.3g} model "
            f"evaluations, more than the {MAX_EVALUATIONS:.0e} a ranking may take; use fewer "
            "samples, a coarser [field] or --point",
        )
    limit = arguments.memory("max_memory", max_memory)
    calibrated = calibration.is_calibrated(study.calibration)
    need = memory_for(study, m, concurrent) if calibrated else 0  # its fit takes the field
    if limit < need:
        raise ParameterError(
            "max_memory",
            f"ranking a calibrated study over {m} field points needs at least "
            f"{format_bytes(need, up=True)}, more than the limit of {format_bytes(limit)}; "
            "use a coarser [field] or --point",
        )
    return points_per_block(study, limit, concurrent)


def check_sobol(
    study: Study,
    samples: int,
    groups: str = "source",
    second_order: bool = False,
    point: tuple[float, float] | None = None,
    max_memory: int | str | None = None,
    concurrent: int = 1,
) -> None:
    """Refuse, before any model run, a ranking too long or too large (:func:`check_size`).

    The arguments are :func:`sobol`'s; a raw study ranked at one ``point`` is
    never refused (one point a machine). ``concurrent``: blocks the run computes at
    once (:func:`~tolalloc.analysis.montecarlo.concurrent_blocks` of its backend), so
    that a limit this check passes is one the run keeps.
    """
    if point is not None and not calibration.is_calibrated(study.calibration):
        return
    space = space_for(study)
    names = space.groups if groups == "source" else joint_groups(study, space)
    g = len(_unique(names))
    evaluations = samples * ((2 * g + 2) if second_order else (g + 2))
    check_size(study, evaluations, max_memory, concurrent)


def _calibrated_outputs(study: Study, machines) -> tuple[np.ndarray, np.ndarray]:
    """Residual pixels (2, k, m) at the field and length changes (k, n_lengths), um."""
    cal = study.calibration
    fit = calibration.correction_for(study, cal)
    r = calibration.calibrated_errors(study, fit, machines)
    mf = len(study.field_mm)
    lengths = np.zeros((r.shape[1], 0))
    if cal.measurands:
        ends = calibration.split_geometry(fit.judged, mf)
        lengths = 1e3 * calibration.length_errors(study.model, cal, ends, r[:, :, mf:])
    return calibration.to_pixels(study, r[:, :, :mf]), lengths


def study_model(
    study: Study,
    point: tuple[float, float] | None = None,
    backend: LocalBackend | DaskBackend | None = None,
    points: int | None = None,
) -> Callable[[np.ndarray], dict]:
    """Unit samples to the study's outputs, evaluated block by block on ``backend``
    (``points`` field points at a time, default all)."""
    backend = LocalBackend() if backend is None else backend
    point_index = None if point is None else _nearest_point(study, point)
    keys = POINT_OUTPUTS if point_index is not None else OUTPUTS

    def model(u):
        jobs = [(point_index, u[i : i + BLOCK_SIZE], points) for i in range(0, len(u), BLOCK_SIZE)]
        out = np.concatenate(list(backend.map(model_task, study, jobs)), axis=1)
        return dict(zip(keys, out, strict=True))

    return model


def _nearest_point(study, point):
    try:
        p = np.asarray(point, dtype=float)
    except (TypeError, ValueError):
        p = np.array([np.nan])
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ParameterError("point", f"expected (x_mm, y_mm), got {point!r}")
    d = np.hypot(*(study.field_mm - p).T)
    i = int(np.argmin(d))
    if d[i] > 1e-9:
        raise ParameterError("point", f"{tuple(p.tolist())} is not a field point of the study")
    return i


def joint_groups(study: Study, space: InputSpace) -> list[str]:
    joint_of = {s: j.name for j in study.chain.joints for s in j.sources}
    return [joint_of[g] for g in space.groups]


def sobol(
    study: Study,
    samples: int = 4096,
    seed: int = 0,
    groups: Literal["source", "joint"] = "source",
    second_order: bool = False,
    point: tuple[float, float] | None = None,
    workers: int | None = None,
    backend: LocalBackend | DaskBackend | None = None,
    max_memory: int | str | None = None,
) -> SobolResult:
    """Sobol indices of the study's worst-over-field errors (or at one ``point``).

    Parameters
    ----------
    study : Study
        The loaded study (:func:`tolalloc.load_study`).
    samples : int
        SALib's N, a power of two; the model runs N (G + 2) machines for G
        groups, N (2G + 2) with ``second_order``.
    seed : int
        Random seed (>= 0) of the scrambled Sobol sequence and the bootstrap.
    groups : {"source", "joint"}
        Rank sources (a profile's coefficients together) or whole joints.
    second_order : bool
        Also the second-order indices.
    point : (float, float), optional
        A field point (mm): rank the signed x and y errors there instead.
    workers : int, optional
        Threads of the default LocalBackend (default: the machine's cores).
    backend : LocalBackend or DaskBackend, optional
        Where the model runs (default: ``workers`` threads here); same numbers.
    max_memory : int or str, optional
        Memory limit, bytes or a size such as ``"2G"`` (default a quarter of this
        machine's): the field is taken a run of points at a time.

    Returns
    -------
    SobolResult
        S1 and ST (with second order, S2) per output and source or joint, with
        their bootstrap intervals.

    Raises
    ------
    ParameterError
        An argument out of range (named by the error's ``parameter``), or a
        ranking too long or too large for ``max_memory`` (:func:`check_size`).
    StudyError
        The study has no tolerance to vary.
    TolallocError
        No output varies over the bands (nothing to rank); one that does not vary is
        left out of the result (:attr:`SobolResult.constant`).
    """
    arguments.study(study)
    samples = check_power_of_two(samples, "samples")
    seed = arguments.seed("seed", seed)
    arguments.choice("groups", groups, ("source", "joint"))
    second_order = arguments.flag("second_order", second_order)
    backend = LocalBackend(workers) if backend is None else check_backend(backend)
    space = InputSpace(study)
    if space.dimension == 0:
        raise StudyError("the study has no tolerances to vary", str(study.path), "[tolerances]")
    if point is not None:  # before any model run; a numpy point becomes a tuple
        _nearest_point(study, point)
        point = tuple(float(v) for v in np.asarray(point, dtype=float))
    group_names = space.groups if groups == "source" else joint_groups(study, space)
    concurrent = concurrent_blocks(backend)
    check_sobol(study, samples, groups, second_order, point, max_memory, concurrent)
    points = points_per_block(study, max_memory, concurrent)
    t = time.perf_counter()
    model = study_model(study, point, backend, points)
    indices, timing = sobol_indices(space.names, group_names, model, samples, seed, second_order)
    timing["total_s"] = time.perf_counter() - t
    return SobolResult(study, indices, samples, seed, groups, second_order, point, timing)


class SobolResult:
    """Sobol indices per output; ``to_pandas()`` for the table, ``plot()`` for bars.

    Parameters
    ----------
    study : Study
        The study ranked.
    indices : dict
        Per output (``"x"``, ``"y"``, ``"combined"``; at a point ``"x"``, ``"y"``),
        SALib's result and ``names``, as :func:`sobol_indices` returns them.
    samples : int
        SALib's N.
    seed : int
        The run's seed.
    groups : {"source", "joint"}
        What was ranked.
    second_order : bool
        Whether ``indices`` hold second-order indices.
    point : (float, float) or None
        The field point ranked, or None for the worst over the field.
    timing : dict
        Seconds: ``sample_s``, ``model_s``, ``analyze_s``, ``total_s``.
    """

    def __init__(
        self,
        study: Study,
        indices: dict,
        samples: int,
        seed: int,
        groups: str,
        second_order: bool,
        point: tuple[float, float] | None,
        timing: dict,
    ):
        self.study, self.indices, self.samples, self.seed = study, indices, samples, seed
        self.groups, self.second_order, self.point, self.timing = (
            groups,
            second_order,
            point,
            timing,
        )
        self.outputs = list(indices)
        expected = POINT_OUTPUTS if point is not None else OUTPUTS
        #: Outputs that do not vary over the bands, so have no indices (not ranked).
        self.constant = [k for k in expected if k not in indices]

    @property
    def evaluations(self) -> int:
        g = len(next(iter(self.indices.values()))["names"])
        return self.samples * ((2 * g + 2) if self.second_order else (g + 2))

    def to_pandas(self) -> pd.DataFrame:
        """One row per output and source (or joint), sorted by ST within each output.

        ``S1_zero`` / ``ST_zero`` mark indices whose interval covers zero: not
        distinguishable from zero (the estimate is shown as it is, not clipped).
        """
        frames = []
        for out, r in self.indices.items():
            df = pd.DataFrame(
                {
                    "output": out,
                    "name": r["names"],
                    "S1": r["S1"],
                    "S1_conf": r["S1_conf"],
                    "ST": r["ST"],
                    "ST_conf": r["ST_conf"],
                }
            )
            df["S1_zero"] = np.abs(df.S1) <= df.S1_conf
            df["ST_zero"] = np.abs(df.ST) <= df.ST_conf
            frames.append(df.sort_values("ST", ascending=False, kind="stable"))
        return pd.concat(frames, ignore_index=True)

    def second_order_to_pandas(self) -> pd.DataFrame:
        """One row per output and pair of sources (or joints) ``a``, ``b``: ``S2``, ``S2_conf``.

        Raises
        ------
        ParameterError
            (``second_order``) The run computed no second-order indices.
        """
        if not self.second_order:
            raise ParameterError(
                "second_order", "this run has no second-order indices: run sobol(second_order=True)"
            )
        rows = []
        for out, r in self.indices.items():
            names = r["names"]
            for i in range(len(names)):
                for j in range(i + 1, len(names)):
                    rows.append(
                        {
                            "output": out,
                            "a": names[i],
                            "b": names[j],
                            "S2": r["S2"][i, j],
                            "S2_conf": r["S2_conf"][i, j],
                        }
                    )
        return pd.DataFrame(rows)

    def to_dict(self) -> dict:
        """The run as ``sobol --json`` prints it: outputs, settings and every index."""
        df = self.to_pandas()
        out = {
            "output": self.outputs,
            "descriptions": {
                k: (POINT_OUTPUTS if self.point else OUTPUTS)[k] for k in self.outputs
            },
            "samples": self.samples,
            "evaluations": self.evaluations,
            "seed": self.seed,
            "groups": self.groups,
            "indices": records(df),
            "constant": self.constant,
        }
        if self.second_order:
            out["second_order"] = records(self.second_order_to_pandas())
        return out

    def plot(self, top: int = 12) -> Figure:
        """Bars of S1 and ST with their intervals, per output.

        Parameters
        ----------
        top : int
            The sources (or joints) shown per output, largest ST first.

        Returns
        -------
        matplotlib.figure.Figure
            Drawn by :func:`tolalloc.report.plots.plot_sobol`.
        """
        from tolalloc.report.plots import plot_sobol

        return plot_sobol(self, arguments.positive_int("top", top))
