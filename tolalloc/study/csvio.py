"""Reading the numeric CSV files engineers hand to tolalloc, with located errors."""

from __future__ import annotations

import numpy as np
import pandas as pd

from tolalloc.errors import TolallocError


def read_csv_text(path, allowed, required=()) -> pd.DataFrame:
    """Read a CSV as text cells, checking its columns.

    Raises
    ------
    TolallocError
        Unreadable file, unknown or missing column, or no data rows.
    """
    path = str(path)
    try:
        df = pd.read_csv(path, dtype=str, skipinitialspace=True, keep_default_na=False)
    except FileNotFoundError:
        raise TolallocError("file not found", path) from None
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise TolallocError(f"not a readable CSV file ({exc})", path) from None
    df.columns = [c.strip() for c in df.columns]
    allowed = list(allowed)
    for col in df.columns:
        if col not in allowed:
            raise TolallocError(f"unknown column; expected some of {_short(allowed)}", path, col)
    for col in required:
        if col not in df.columns:
            raise TolallocError("missing required column", path, col)
    if len(df) == 0:
        raise TolallocError("no data rows", path)
    return df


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
        raise TolallocError(
            f"row {i + 1}: expected a finite number, got {col.iloc[i]!r}", path, col.name
        )
    return values.astype(float)


def _short(names) -> str:
    return ", ".join(names[:6]) + (f", ... ({len(names)} in all)" if len(names) > 6 else "")
