"""Reading the numeric CSV files engineers hand to tolalloc, with located errors."""

from __future__ import annotations

import numpy as np
import pandas as pd

from tolalloc.errors import StudyError


def read_csv_text(path, allowed, required=()) -> pd.DataFrame:
    """Read a CSV as text cells, checking its columns.

    Raises
    ------
    StudyError
        Unreadable file, unknown or missing column, or no data rows.
    """
    path = str(path)
    try:
        df = pd.read_csv(path, dtype=str, skipinitialspace=True, keep_default_na=False)
    except FileNotFoundError:
        raise StudyError("file not found", path) from None
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise StudyError(f"not a readable CSV file ({exc})", path) from None
    check_columns(df, allowed, path)
    for col in required:
        if col not in df.columns:
            raise StudyError("missing required column", path, col)
    if len(df) == 0:
        raise StudyError("no data rows", path)
    return df


def check_columns(df: pd.DataFrame, allowed, path: str, header: bool = True) -> None:
    """Rows as long as the header, and its columns known and distinct (names stripped
    in place); ``header=False`` for a later chunk of a file, whose rows only are checked.

    pandas takes the leading fields of rows longer than the header as an index, so
    that every value would land one column over: refused here.
    """
    if not isinstance(df.index, pd.RangeIndex):
        raise StudyError(
            f"data rows have more fields than the header's {len(df.columns)} columns",
            path,
        )
    if not header:
        return
    df.columns = [c.strip() for c in df.columns]
    allowed = list(allowed)
    for col in df.columns:
        if col in allowed:
            continue
        stem, _, suffix = col.rpartition(".")
        if suffix.isdigit() and stem in df.columns:  # pandas renames a repeated name a.1
            raise StudyError("the column appears more than once", path, stem)
        raise StudyError(f"unknown column; expected some of {_short(allowed)}", path, col)


def read_numeric_csv(path, allowed, required=()) -> pd.DataFrame:
    """Read a CSV whose every cell is a finite number (see :func:`read_csv_text`).

    A cell that is not a finite number is reported by its data row, counted
    from 1, and column.
    """
    df = read_csv_text(path, allowed, required)
    return df.apply(lambda col: to_numbers(col, str(path)))


def to_numbers(col: pd.Series, path: str, allow_empty=False) -> pd.Series:
    """A text column as floats; empty cells become NaN where ``allow_empty``."""
    text = col.str.strip()
    values = pd.to_numeric(text, errors="coerce")
    bad = ~np.isfinite(values.to_numpy(dtype=float))
    if allow_empty:
        bad &= text.to_numpy() != ""
    if bad.any():
        i = int(np.argmax(bad))
        raise StudyError(
            f"row {i + 1}: expected a finite number, got {col.iloc[i]!r}", path, col.name
        )
    return values.astype(float)


def read_rail_table(path, travel_mm) -> np.ndarray:
    """A rail profile's measured table: ``position_mm, value`` rows covering the travel.

    Parameters
    ----------
    path : str or Path
        CSV with columns ``position_mm`` and ``value`` (drawing units).
    travel_mm : (float, float)
        The rail's travel, which the table must cover.

    Returns
    -------
    ndarray, shape (k, 2)
        Rows of strictly increasing ``position_mm`` and their ``value``.

    Raises
    ------
    StudyError
        Naming the file (and the column where one is at fault).
    """
    columns = ("position_mm", "value")
    table = read_numeric_csv(path, columns, required=columns)[list(columns)].to_numpy()
    if len(table) < 2:
        raise StudyError("expected at least two rows of position_mm, value", str(path))
    if np.any(np.diff(table[:, 0]) <= 0):
        raise StudyError("expected strictly increasing position_mm", str(path))
    lo, hi = travel_mm
    if table[0, 0] > lo or table[-1, 0] < hi:
        raise StudyError(
            f"covers {table[0, 0]:g} to {table[-1, 0]:g} mm but the rail travels "
            f"{lo:g} to {hi:g} mm; the table must cover the whole travel",
            str(path),
        )
    return table


def _short(names) -> str:
    return ", ".join(names[:6]) + (f", ... ({len(names)} in all)" if len(names) > 6 else "")
