"""First-order sensitivities: the paper's Tables 2 and 3 evaluated over the
field, and Fig. 5's shares of each source within its group."""

from __future__ import annotations

import numpy as np
import pandas as pd

DIRECTIONS = ("x", "y")


def jacobian_px(study, points=None):
    """Image error in pixels per drawing unit of each source.

    Returns
    -------
    J : ndarray, shape (2, m, S)
        ``J[0]`` x pixels, ``J[1]`` y pixels, per um / arcsec (the study's units).
    """
    points = study.field_mm if points is None else points
    J = study.model.jacobian(points)
    pitch = np.array([study.camera.scan_pitch_mm, study.camera.pixel_pitch_mm])
    return J * study.scale / pitch[:, None, None]


def sensitivity_table(study) -> pd.DataFrame:
    """Largest |sensitivity| over the study's field, per source and direction.

    Returns
    -------
    DataFrame
        One row per source and direction: ``name``, ``kind`` (linear/angular),
        ``direction``, ``max_abs`` (mm/mm or mm/rad; y in image-plane mm),
        ``max_abs_unit``, ``max_abs_px`` (pixels per drawing unit), ``px_unit``,
        and ``share_pct``, the share of ``max_abs`` within its kind and
        direction (the paper's Fig. 5).
    """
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
