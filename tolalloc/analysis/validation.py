"""The paper's validation experiment (sec. 4.2, eq. 19): sensitivities measured
on a real machine against the model's.

For each source and key point the slope of the measured pixel coordinate
against the source's set value is fitted by least squares and converted to
model units (x: object mm per line via the scan pitch; y: image-plane mm per
pixel via the pixel pitch), then compared with the first-order sensitivity.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from scipy import stats

from tolalloc import arguments
from tolalloc.analysis.points import check_points
from tolalloc.errors import ParameterError, StudyError
from tolalloc.study.csvio import read_csv_text, to_numbers
from tolalloc.study.units import source_kind

if TYPE_CHECKING:
    from tolalloc.study.loader import Study

THRESHOLD_PCT = 5.0
_COLUMNS = ("source", "value", "x_mm", "y_mm", "x_px", "y_px")


def read_measurements(study: Study, path: str | os.PathLike) -> pd.DataFrame:
    """The measurement CSV: one row per image taken (repeats allowed).

    Columns ``source`` (a source name), ``value`` (its set error, drawing units),
    ``x_mm``, ``y_mm`` (the key point on the object) and ``x_px`` and/or ``y_px``
    (the key point's measured image coordinate, pixels).

    Parameters
    ----------
    study : Study
        The study whose sources the rows name.
    path : str or path-like
        The CSV file.

    Returns
    -------
    DataFrame
        The columns above, ``source`` as text and the others as floats (NaN
        where a pixel cell is empty).

    Raises
    ------
    StudyError
        A missing or unknown column, an unknown source, a cell that is not a number.
    """
    path = str(path)
    df = read_csv_text(path, _COLUMNS, required=("source", "value", "x_mm", "y_mm"))
    if "x_px" not in df.columns and "y_px" not in df.columns:
        raise StudyError("missing column: give x_px, y_px or both", path, "x_px")
    df["source"] = df["source"].str.strip()
    unknown = sorted(set(df.source) - set(study.sources))
    if unknown:
        row = int(np.argmax(df.source == unknown[0]))
        raise StudyError(f"row {row + 1}: unknown source {unknown[0]!r}", path, "source")
    for col in [c for c in _COLUMNS[1:] if c in df.columns]:
        # a key point may be measured in one direction only: empty pixel cells are allowed
        df[col] = to_numbers(df[col], path, allow_empty=col.endswith("_px"))
    return df


def validate(
    study: Study,
    measurements: pd.DataFrame,
    threshold_pct: float = THRESHOLD_PCT,
    path: str | None = None,
) -> pd.DataFrame:
    """Measured against predicted sensitivity, per source, key point and direction.

    Parameters
    ----------
    study : Study
        The loaded study (:func:`tolalloc.load_study`).
    measurements : DataFrame
        As :func:`read_measurements` returns it: ``source``, ``value`` (drawing
        units), ``x_mm``, ``y_mm`` and ``x_px`` and/or ``y_px`` (pixels).
    threshold_pct : float
        Flag a deviation beyond this, percent (> 0).
    path : str, optional
        The file the measurements came from, named in the errors.

    Returns
    -------
    DataFrame
        ``source``, ``direction``, ``x_mm``, ``y_mm``, ``n`` (images), ``measured``
        and ``measured_se`` (its standard error) and ``predicted``, both in model
        units (mm/mm or mm/rad; y in image-plane mm), ``unit``, ``measured_px``
        (pixels per drawing unit), ``deviation_pct`` and ``flagged`` (deviation
        beyond ``threshold_pct``, or a significant slope where none is predicted).
    """
    arguments.study(study)
    threshold_pct = arguments.positive_number("threshold_pct", threshold_pct, " (percent)")
    _check_measurements(study, measurements, path)
    rows = []
    pitch = {"x": study.camera.scan_pitch_mm, "y": study.camera.pixel_pitch_mm}
    for (source, x, y), group in measurements.groupby(["source", "x_mm", "y_mm"], sort=False):
        i = study.sources.index(source)
        if group["value"].nunique() < 2:
            raise _data_error(
                f"source {source!r} at key point ({x:g}, {y:g}) was set to a single value; "
                "a slope needs at least two different values",
                path,
                "value",
            )
        J = study.model.jacobian(np.array([[x, y]]))[:, 0, i]
        for d, direction in enumerate("xy"):
            column = f"{direction}_px"
            if column not in group or group[column].isna().all():
                continue
            rows_d = group[group[column].notna()]
            if rows_d["value"].nunique() < 2:
                raise _data_error(
                    f"{column} of {source!r} at ({x:g}, {y:g}) is measured at a single value",
                    path,
                    column,
                )
            fit = stats.linregress(rows_d["value"], rows_d[column])
            to_model = pitch[direction] / study.scale[i]
            rows.append(
                _row(
                    source, direction, x, y, len(rows_d), fit, to_model, J[d], study, threshold_pct
                )
            )
    if not rows:
        raise _data_error("no row has an x_px or y_px value: nothing to compare", path, "x_px")
    return pd.DataFrame(rows)


def _data_error(message, path, column):
    """A StudyError for a measurement file; a ParameterError for a frame passed in."""
    if path is None:
        return ParameterError("measurements", f"{column}: {message}")
    return StudyError(message, path, column)


def _check_measurements(study, df, path=None):
    if not isinstance(df, pd.DataFrame):
        raise ParameterError("measurements", f"expected a DataFrame, got {type(df).__name__}")
    missing = [c for c in ("source", "value", "x_mm", "y_mm") if c not in df.columns]
    if missing or not ({"x_px", "y_px"} & set(df.columns)):
        need = missing[0] if missing else "x_px or y_px"
        raise ParameterError("measurements", f"missing column {need}")
    if df.empty:
        raise ParameterError("measurements", "no data rows")
    unknown = sorted(set(df.source) - set(study.sources))
    if unknown:
        raise ParameterError("measurements", f"unknown source {unknown[0]!r}")
    keys = df[["x_mm", "y_mm"]].drop_duplicates()
    check_points(study, keys.to_numpy(), path, "measurements")  # where the machine sees them


def _row(source, direction, x, y, n, fit, to_model, predicted, study, threshold_pct):
    measured, se = fit.slope * to_model, fit.stderr * to_model
    if predicted != 0:
        deviation = 100.0 * (measured - predicted) / predicted
        flagged = abs(deviation) > threshold_pct
    else:
        deviation, flagged = float("nan"), abs(measured) > 3.0 * se
    return {
        "source": source,
        "direction": direction,
        "x_mm": x,
        "y_mm": y,
        "n": n,
        "measured": measured,
        "measured_se": se,
        "predicted": predicted,
        "unit": "mm/mm" if source_kind(source) == "linear" else "mm/rad",
        "measured_px": fit.slope,
        "px_unit": f"px/{study.drawing_units(source)}",
        "deviation_pct": deviation,
        "flagged": bool(flagged),
    }
