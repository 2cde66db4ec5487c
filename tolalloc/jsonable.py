"""Turning numpy and pandas values into plain JSON values (NaN becomes null)."""

from __future__ import annotations

import numpy as np


def clean(value):
    if isinstance(value, np.bool_ | bool):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating | float):
        return float(value) if np.isfinite(value) else None
    return value


def records(df) -> list[dict]:
    """A DataFrame as a list of JSON-ready records."""
    return [{k: clean(v) for k, v in row.items()} for row in df.to_dict(orient="records")]
