"""Reading the numeric CSV files engineers hand to tolalloc, with located errors."""

from __future__ import annotations

import numpy as np
import pandas as pd

from .errors import TolallocError


def read_numeric_csv(path, allowed, required=()) -> pd.DataFrame:
    """Read a CSV whose every cell is a finite number.

    Parameters
    ----------
    path : path-like
    allowed : iterable of str
        Column names that may appear.
    required : iterable of str
        Column names that must appear.

    Raises
    ------
    TolallocError
        Unreadable file, unknown or missing column, or a cell that is not a
        finite number (naming its data row, counted from 1, and column).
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
    return df.apply(lambda col: _to_numbers(col, path))


def _to_numbers(col: pd.Series, path: str) -> pd.Series:
    values = pd.to_numeric(col.str.strip(), errors="coerce")
    bad = ~np.isfinite(values.to_numpy(dtype=float))
    if bad.any():
        i = int(np.argmax(bad))
        raise TolallocError(
            f"row {i + 1}: expected a finite number, got {col.iloc[i]!r}", path, col.name
        )
    return values.astype(float)


def _short(names) -> str:
    return ", ".join(names[:6]) + (f", ... ({len(names)} in all)" if len(names) > 6 else "")
