"""First-order sensitivities: the paper's Tables 2 and 3 evaluated over the
field, and Fig. 5's shares of each source within its group."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike

from tolalloc import arguments

if TYPE_CHECKING:
    from tolalloc.study.loader import Study

DIRECTIONS = ("x", "y")


def jacobian_px(study: Study, points: ArrayLike | None = None) -> np.ndarray:
    """Image error in pixels per drawing unit of each source.

    Parameters
    ----------
    study : Study
        The loaded study (:func:`tolalloc.load_study`).
    points : array_like, shape (m, 2), optional
        Object points in mm; default the study's field.

    Returns
    -------
    J : ndarray, shape (2, m, S)
        ``J[0]`` x pixels, ``J[1]`` y pixels, per um / arcsec (the study's units).
    """
    arguments.study(study)
    points = study.field_mm if points is None else arguments.points("points", points)
    J = study.model.jacobian(points)
    pitch = np.array([study.camera.scan_pitch_mm, study.camera.pixel_pitch_mm])
    return J * study.scale / pitch[:, None, None]


def sensitivity_table(study: Study) -> pd.DataFrame:
    """Largest |sensitivity| over the study's field, per source and direction.

    Parameters
    ----------
    study : Study
        The loaded study (:func:`tolalloc.load_study`).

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
    max_abs = np.abs(study.model.jacobian(study.field_mm)).max(axis=1)
    max_px = np.abs(jacobian_px(study)).max(axis=1)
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


def calibration_table(study: Study) -> pd.DataFrame:
    """What the study's calibration removes of each first-order column.

    Columns are the sources and, for a rail profile, its terms (``delta23sx.sin``,
    ``.cos``; ``delta23sy.P0`` .. for a polynomial; ``drift.<source>``), from
    :func:`tolalloc.analysis.calibration.removed_share`.

    Parameters
    ----------
    study : Study

    Returns
    -------
    DataFrame
        One row per column and direction: ``name`` (the column), ``source``,
        ``term`` (``""`` for a source's own column), ``direction``,
        ``raw_max_px`` and ``calibrated_max_px`` (largest |sensitivity| over the
        field, pixels per drawing unit) and ``removed_pct``
        (``100 (1 - calibrated / raw)``; negative where calibration adds error);
        ``half_band``, the column's half-band (drawing units), and ``raw_band_px``,
        ``calibrated_band_px``: the largest error the column gives at its
        half-band, raw and after calibration, pixels.
    """
    from tolalloc.analysis import calibration  # it imports this module

    arguments.study(study)
    raw, cal, removed, names = calibration.removed_share(study, study.calibration)
    half = np.sqrt(np.diag(calibration.first_order(study, study.calibration).columns.band))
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
    raw, cal = out.raw_max_px.to_numpy(), out.calibrated_max_px.to_numpy()
    with np.errstate(divide="ignore", invalid="ignore"):
        out["removed_pct"] = np.where(raw > 0, 100.0 * (1.0 - cal / raw), 0.0)
    return out
