"""Evaluating given machines: error vectors in drawing units to image errors."""

from __future__ import annotations

import numpy as np
import pandas as pd

from tolalloc.study.csvio import read_numeric_csv


def evaluate(study, errors: pd.DataFrame, points=None) -> pd.DataFrame:
    """Exact image error of each machine at each point.

    Parameters
    ----------
    study : Study
    errors : DataFrame
        One row per machine, columns named by source, values in the study's
        drawing units; absent columns are zero.
    points : array_like, shape (m, 2), optional
        Object points in mm; default the study's field.

    Returns
    -------
    DataFrame
        ``row`` (machine, counted from 1), ``x_mm``, ``y_mm``, ``err_x_mm``
        (object mm along the scan), ``err_y_mm`` (image-plane mm),
        ``err_x_px``, ``err_y_px``.
    """
    points = study.field_mm if points is None else np.asarray(points, dtype=float)
    values = errors.reindex(columns=study.sources, fill_value=0.0).to_numpy(dtype=float)
    ex, ey = study.model.image_error(values * study.scale, points)
    px, py = study.camera.to_pixels(ex, ey)
    n, m = ex.shape
    return pd.DataFrame(
        {
            "row": np.repeat(np.arange(1, n + 1), m),
            "x_mm": np.tile(points[:, 0], n),
            "y_mm": np.tile(points[:, 1], n),
            "err_x_mm": ex.ravel(),
            "err_y_mm": ey.ravel(),
            "err_x_px": px.ravel(),
            "err_y_px": py.ravel(),
        }
    )


def read_errors(study, path) -> pd.DataFrame:
    """Machines' error vectors from a CSV with columns named by source."""
    return read_numeric_csv(path, study.sources)


def read_points(path) -> np.ndarray:
    """Object points ``(m, 2)`` from a CSV with columns ``x_mm``, ``y_mm``."""
    df = read_numeric_csv(path, ("x_mm", "y_mm"), required=("x_mm", "y_mm"))
    return df[["x_mm", "y_mm"]].to_numpy()
