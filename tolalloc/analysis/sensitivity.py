"""First-order sensitivities: the paper's Tables 2 and 3 evaluated over the
field, and Fig. 5's shares of each source within its group.

The tables are maxima over the field, taken a run of points at a time
(:func:`jacobian_runs`): memory is bounded in the field's size, and a maximum
does not depend on the runs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike

from tolalloc import arguments
from tolalloc.analysis.points import check_points
from tolalloc.analysis.streaming import block_points, point_slices

if TYPE_CHECKING:
    from tolalloc.study.loader import Study

DIRECTIONS = ("x", "y")
#: Working bytes per point and source of the Jacobian and what is made of it:
#: the chain's frames and generator actions, J, its pixels and their products
#: with the bands (measured: about 160 per point and source; with a margin).
JACOBIAN_WORK = 320
#: What a process takes before the first run of points (interpreter, numpy, study).
JACOBIAN_BASE = 320 * 2**20


def jacobian_runs(study: Study, m: int | None = None, max_memory: int | str | None = None):
    """Runs of ``m`` points (default the field's) for Jacobians within ``max_memory``.

    Parameters
    ----------
    study : Study
    m : int, optional
        Points.
    max_memory : int or str, optional
        Bytes or a size such as ``"2G"``; default a quarter of this machine's memory.

    Returns
    -------
    list of slice
        Consecutive runs covering ``0 .. m - 1``.

    Raises
    ------
    ParameterError
        (``max_memory``) The limit is too small for even a short run.
    """
    limit = arguments.memory("max_memory", max_memory)
    m = len(study.field_mm) if m is None else m
    work = JACOBIAN_WORK * (len(study.sources) + 4)
    size = block_points(m, limit, work, 64, JACOBIAN_BASE, "the first-order sensitivities")
    return point_slices(m, size)


def jacobian_px(study: Study, points: ArrayLike | None = None) -> np.ndarray:
    """Image error in pixels per drawing unit of each source.

    Parameters
    ----------
    study : Study
        The loaded study (:func:`tolalloc.load_study`).
    points : array_like, shape (m, 2), optional
        Object points in mm, below the camera and scanned within the rail's travel;
        default the study's field.

    Returns
    -------
    J : ndarray, shape (2, m, S)
        ``J[0]`` x pixels, ``J[1]`` y pixels, per um / arcsec (the study's units).

    Raises
    ------
    ParameterError
        Points of another shape, not finite, or not seen by the machine.
    """
    arguments.study(study)
    points = study.field_mm if points is None else check_points(study, points)
    J = study.model.jacobian(points)
    pitch = np.array([study.camera.scan_pitch_mm, study.camera.pixel_pitch_mm])
    return J * study.scale / pitch[:, None, None]


def sensitivity_table(study: Study, max_memory: int | str | None = None) -> pd.DataFrame:
    """Largest |sensitivity| over the study's field, per source and direction.

    Parameters
    ----------
    study : Study
        The loaded study (:func:`tolalloc.load_study`).
    max_memory : int or str, optional
        Memory limit, bytes or a size such as ``"2G"`` (default a quarter of
        this machine's): the field is taken a run of points at a time.

    Returns
    -------
    DataFrame
        One row per source and direction: ``name``, ``kind`` (linear/angular),
        ``direction``, ``max_abs`` (mm/mm or mm/rad; y in image-plane mm),
        ``max_abs_unit``, ``max_abs_px`` (pixels per drawing unit), ``px_unit``,
        and ``share_pct``, the share of ``max_abs`` within its kind and
        direction (the paper's Fig. 5).
    """
    arguments.study(study)
    max_abs, max_px = _field_maxima(study, max_memory)
    kinds = np.array(study.kinds)
    rows = []
    for d, direction in enumerate(DIRECTIONS):
        totals = {k: max_abs[d, kinds == k].sum() for k in ("linear", "angular")}
        for i, name in enumerate(study.sources):
            kind = kinds[i]
            total = totals[kind]
            rows.append(
                {
                    "name": name,
                    "kind": kind,
                    "direction": direction,
                    "max_abs": max_abs[d, i],
                    "max_abs_unit": "mm/mm" if kind == "linear" else "mm/rad",
                    "max_abs_px": max_px[d, i],
                    "px_unit": f"px/{study.drawing_units(name)}",
                    "share_pct": 100.0 * max_abs[d, i] / total if total > 0 else 0.0,
                }
            )
    return pd.DataFrame(rows)


def _field_maxima(study, max_memory) -> tuple[np.ndarray, np.ndarray]:
    """Largest |J| (2, S) over the field in model units and in pixels, run by run."""
    pitch = np.array([study.camera.scan_pitch_mm, study.camera.pixel_pitch_mm])
    max_abs = max_px = None
    for rows in jacobian_runs(study, None, max_memory):
        J = np.abs(study.model.jacobian(study.field_mm[rows]))
        a = J.max(axis=1)
        # As jacobian_px scales, per element: the maximum of the scaled values.
        b = (J * study.scale / pitch[:, None, None]).max(axis=1)
        max_abs = a if max_abs is None else np.maximum(max_abs, a)
        max_px = b if max_px is None else np.maximum(max_px, b)
        del J
    return max_abs, max_px


def calibration_table(study: Study, max_memory: int | str | None = None) -> pd.DataFrame:
    """What the study's calibration removes of each first-order column.

    Columns are the sources and, for a rail profile, its terms (``delta23sx.sin``,
    ``.cos``; ``delta23sy.P0`` .. for a polynomial; ``drift.<source>``), from
    :func:`tolalloc.analysis.calibration.removed_share`.

    Parameters
    ----------
    study : Study
    max_memory : int or str, optional
        Memory limit, bytes or a size such as ``"2G"``: the field is taken a
        run of points at a time (:func:`tolalloc.analysis.stacks.calibrated_runs`).

    Returns
    -------
    DataFrame
        One row per column and direction: ``name`` (the column), ``source``,
        ``term`` (``""`` for a source's own column), ``direction``,
        ``raw_max_px`` and ``calibrated_max_px`` (largest |sensitivity| over the
        field, pixels per drawing unit) and ``removed_pct``
        (``100 (1 - calibrated / raw)``; negative where calibration adds error, NaN
        where it adds error to a column without any raw:
        :func:`~tolalloc.analysis.calibration.removed_pct`);
        ``half_band``, the column's half-band (drawing units), and ``raw_band_px``,
        ``calibrated_band_px``: the largest error the column gives at its
        half-band, raw and after calibration, pixels.
    """
    from tolalloc.analysis import calibration  # it imports this module
    from tolalloc.analysis.stacks import calibrated_runs

    arguments.study(study)
    raw = cal = None
    for rows in calibrated_runs(study, max_memory):
        r, c, _, names = calibration.removed_share(study, study.calibration, study.field_mm[rows])
        raw = r if raw is None else np.maximum(raw, r)
        cal = c if cal is None else np.maximum(cal, c)
    removed = calibration.removed_pct(raw, cal)  # as removed_share, of the maxima
    one = study.field_mm[:1]  # the bands do not depend on the points
    half = np.sqrt(np.diag(calibration.first_order(study, study.calibration, one).columns.band))
    rows = []
    for d, direction in enumerate(DIRECTIONS):
        for k, name in enumerate(names):
            source, _, term = name.partition(".")
            if source == "drift":
                source, term = term, "drift"
            rows.append(
                {
                    "name": name,
                    "source": source,
                    "term": term,
                    "direction": direction,
                    "raw_max_px": float(raw[d, k]),
                    "calibrated_max_px": float(cal[d, k]),
                    "removed_pct": float(removed[d, k]),
                    "half_band": float(half[k]),
                    "raw_band_px": float(raw[d, k] * half[k]),
                    "calibrated_band_px": float(cal[d, k] * half[k]),
                }
            )
    return pd.DataFrame(rows)


def removed_by_source(table: pd.DataFrame) -> pd.DataFrame:
    """:func:`calibration_table` per source and direction (a profile: its largest term).

    Returns
    -------
    DataFrame
        Indexed by ``(source, direction)``: ``raw_max_px``, ``calibrated_max_px``
        and ``removed_pct`` of the two maxima.
    """
    own = table[table.term != "drift"]
    out = own.groupby(["source", "direction"], sort=False)[
        ["raw_max_px", "calibrated_max_px"]
    ].max()
    from tolalloc.analysis.calibration import removed_pct  # it imports this module

    out["removed_pct"] = removed_pct(out.raw_max_px, out.calibrated_max_px)
    return out
