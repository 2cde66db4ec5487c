"""Analytical tolerance stacks from the first-order model, in pixels.

Computed a run of field points at a time, sized to a memory limit; every
stack is per point and summed over sources point by point (no matrix product,
whose rounding may depend on the run's length), so the runs change no bit.
"""

from __future__ import annotations

import numpy as np

from tolalloc import arguments
from tolalloc.analysis.moments import rail_table_shift_px, source_bands
from tolalloc.analysis.sensitivity import JACOBIAN_BASE, jacobian_px, jacobian_runs
from tolalloc.analysis.streaming import block_points, point_slices

BENDER = 1.5
#: The most field points an allocation's surrogate takes: it has a second-order
#: cone (RSS) or a linear row (WC) per point and direction, all in one solve,
#: whose compilation grows with them (about a second per thousand points).
MAX_SURROGATE_POINTS = 10_000
#: Working bytes per point and first-order column of the calibrated first order:
#: the columns and their residual (measured: about 100 per column on the
#: calibrated paper study, with profile terms; the target noise's share is a
#: variance per point, linear in the run).
CALIBRATED_WORK = {"per_column": 160}


def calibrated_stacks(
    study, coverage: float = 3.0, max_memory: int | str | None = None
) -> dict[str, np.ndarray]:
    """The first-order stacks of the residual after the study's calibration.

    Profiles enter as their terms (:func:`tolalloc.analysis.calibration.first_order`).

    Parameters
    ----------
    study : Study
    coverage : float
        Standard deviations of the target noise's share (> 0).
    max_memory : int or str, optional
        Memory limit, bytes or a size such as ``"2G"`` (default a quarter of
        this machine's): sets the runs of field points.

    Returns
    -------
    dict
        ``wc_px``, ``rss_px``, ``bender_px``: arrays of shape (2, m) over the
        field; ``length_rss_um``: shape (k,), one per measurand (empty without).
    """
    from tolalloc.analysis import calibration  # imports this package's sensitivity

    cal = study.calibration
    parts = []
    for rows in calibrated_runs(study, max_memory):
        fo = calibration.first_order(study, cal, study.field_mm[rows])
        parts.append(
            {
                f"{k}_px": calibration.to_pixels(study, v)
                for k, v in fo.stacks(coverage, BENDER).items()
            }
        )
    out = {k: np.concatenate([p[k] for p in parts], axis=1) for k in parts[0]}
    lengths = calibration.length_stacks(study, cal, coverage) if cal.measurands else np.zeros(0)
    return out | {"length_rss_um": lengths}


def calibrated_runs(study, max_memory: int | str | None = None) -> list[slice]:
    """Runs of field points for the calibrated first order within ``max_memory``.

    Every array of a run is linear in its ``b`` points (the first-order columns
    and their residual; the target noise as a variance per point), so a run
    can take the whole field when the limit allows it.
    """
    limit = arguments.memory("max_memory", max_memory)
    m = len(study.field_mm)
    # Upper bound on the columns: each source's own, and up to 8 profile terms a tolerance.
    columns = len(study.sources) + 8 * len(study.tolerances)
    mt = len(study.calibration.target_mm)
    work = CALIBRATED_WORK["per_column"] * columns
    base = JACOBIAN_BASE + target_bytes(study)
    what = f"the calibrated first order (target of {mt} points)"
    return point_slices(m, block_points(m, limit, work, 64, base, what))


def target_bytes(study) -> int:
    """Memory of fitting the study's calibration target, bytes: the fit's weights as a
    square (2 mt)^2 matrix and its least-squares solution's copies (three of them)."""
    if study.calibration.n_parameters == 0:
        return 0
    return 3 * 8 * (2 * len(study.calibration.target_mm)) ** 2


def stacks(study, points=None, max_memory: int | str | None = None) -> dict[str, np.ndarray]:
    """Worst-case, RSS and Bender-inflated RSS stacks at every field point.

    Each is a mean-shift term plus a spread term over the half-bands ``t_i``:
    ``|sum a_i c_i + r| + sum |a_i| t_i`` (worst case, ``c_i`` the centre of
    source i's range), ``|sum a_i mu_i + r| + sqrt(sum a_i^2 t_i^2)`` (RSS,
    ``mu_i`` its actual mean) or RSS with the root-sum-square times 1.5
    (Bender). ``r`` is the measured rail tables' shift of the point
    (:func:`~tolalloc.analysis.moments.rail_table_shift_px`).

    Parameters
    ----------
    study : Study
    points : ndarray, shape (m, 2), optional
        Object points in mm; the study's field by default.
    max_memory : int or str, optional
        Memory limit, bytes or a size such as ``"2G"`` (default a quarter of
        this machine's): sets the runs of points (no bit depends on it).

    Returns
    -------
    dict
        ``wc_px``, ``rss_px``, ``bender_px``: arrays of shape (2, m), x and y.
    """
    arguments.study(study)
    P = study.field_mm if points is None else arguments.points("points", points)
    bands = source_bands(study)
    parts = [_stacks_at(study, P[rows], bands) for rows in jacobian_runs(study, len(P), max_memory)]
    return {k: np.concatenate([p[k] for p in parts], axis=1) for k in parts[0]}


def _stacks_at(study, points, bands) -> dict[str, np.ndarray]:
    J = jacobian_px(study, points)
    tables = rail_table_shift_px(study, points)
    rss = np.sqrt(np.sum((J * bands.half) ** 2, axis=-1))
    shift = np.abs(np.sum(J * bands.mean, axis=-1) + tables)
    return {
        "wc_px": np.abs(np.sum(J * bands.centre, axis=-1) + tables)
        + np.sum(np.abs(J) * bands.half, axis=-1),
        "rss_px": shift + rss,
        "bender_px": shift + BENDER * rss,
    }


def check_surrogate_size(study) -> None:
    """Refuse, before any work, a field too large for the allocation's surrogate.

    Raises
    ------
    StudyError
        (``[field]``) More than :data:`MAX_SURROGATE_POINTS` points: the message
        gives the cones the surrogate would need and the limit.
    """
    from tolalloc.errors import StudyError

    m = len(study.field_mm)
    if m > MAX_SURROGATE_POINTS:
        raise StudyError(
            f"the allocation's surrogate has a constraint per field point and direction: "
            f"{m} field points would need {2 * m} cones, at most {MAX_SURROGATE_POINTS} points "
            f"({2 * MAX_SURROGATE_POINTS} cones) are allowed; allocate on a coarser grid and "
            "check the result with simulate on this field",
            str(study.path),
            "[field]",
        )
