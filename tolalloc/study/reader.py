"""Typed, located access to a parsed TOML document: every failure names the
file, the key and what was expected."""

from __future__ import annotations

import difflib
import math

from tolalloc.errors import StudyError

_MISSING = object()
#: The most points a grid ([field], a calibration target) may have: 2000 x 2000. A study
#: of that many loads in about 0.5 GB; every analysis then streams over it.
MAX_POINTS = 4_000_000
#: Object coordinates beyond this (mm, 1 km) are no part of a machine: their images overflow.
MAX_COORD_MM = 1e6


def describe(value) -> str:
    if isinstance(value, str):
        return f"the string {value!r}"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    return repr(value)


def did_you_mean(word: str, choices) -> str:
    """``" (did you mean 'x'?)"`` for the closest of ``choices``, or ``""`` if none is close.

    Parameters
    ----------
    word : str
        What the file says.
    choices : iterable of str
        What it may say.

    Returns
    -------
    str
        Ready to append to a message.
    """
    choices = [str(c) for c in choices]
    # A slip of case ("delta12X") beats any other near miss.
    close = [c for c in choices if c.lower() == word.lower()]
    close = close or difflib.get_close_matches(word, choices, n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


class Reader:
    """Reads values out of nested dicts on behalf of one file."""

    def __init__(self, path):
        self.path = str(path)

    def fail(self, where: str, message: str):
        """Raise :class:`~tolalloc.errors.StudyError` at key ``where`` of this file."""
        raise StudyError(message, self.path, where)

    def keys(self, table: dict, allowed, where: str):
        unknown = sorted(set(table) - set(allowed))
        if unknown:
            hint = did_you_mean(unknown[0], allowed)
            self.fail(where, f"unknown key {unknown[0]!r}{hint}; expected one of {sorted(allowed)}")

    def table(self, parent: dict, key: str, where: str, default=_MISSING) -> dict:
        value = parent.get(key, default)
        if value is _MISSING:
            self.fail(where, f"missing required table [{key}]")
        if not isinstance(value, dict):
            self.fail(where, f"expected a table, got {describe(value)}")
        return value

    def number(self, table: dict, key: str, where: str, default=_MISSING, check=None):
        """A finite float; ``check`` is ``"positive"``, ``"nonnegative"`` or None."""
        value = table.get(key, default)
        loc = f"{where} {key}"
        if value is _MISSING:
            self.fail(loc, "missing required key")
        return self.as_number(value, loc, check)

    def as_number(self, value, loc: str, check=None) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(loc, f"expected a number, got {describe(value)}")
        if not math.isfinite(value):
            self.fail(loc, f"expected a finite number, got {value}")
        if check == "positive" and value <= 0:
            self.fail(loc, f"expected a positive number, got {value}")
        if check == "nonnegative" and value < 0:
            self.fail(loc, f"expected a number >= 0, got {value}")
        return float(value)

    def integer(self, table: dict, key: str, where: str, default=_MISSING, minimum=None) -> int:
        value = table.get(key, default)
        loc = f"{where} {key}"
        if value is _MISSING:
            self.fail(loc, "missing required key")
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(loc, f"expected an integer, got {describe(value)}")
        if minimum is not None and value < minimum:
            self.fail(loc, f"expected an integer >= {minimum}, got {value}")
        return value

    def numbers(self, table: dict, key: str, where: str, length: int, default=_MISSING):
        value = table.get(key, default)
        loc = f"{where} {key}"
        if value is _MISSING:
            self.fail(loc, "missing required key")
        if not isinstance(value, list) or len(value) != length:
            self.fail(loc, f"expected a list of {length} numbers, got {describe(value)}")
        return tuple(self.as_number(v, f"{loc}[{i}]") for i, v in enumerate(value))

    def coordinates(self, table: dict, key: str, where: str, length: int = 2):
        """:meth:`numbers` that are object coordinates, mm: within :data:`MAX_COORD_MM`."""
        values = self.numbers(table, key, where, length)
        for i, v in enumerate(values):
            if not abs(v) <= MAX_COORD_MM:
                self.fail(
                    f"{where} {key}[{i}]",
                    f"expected a coordinate within +-{MAX_COORD_MM:g} mm, got {v!r}",
                )
        return values

    def count_points(self, n: int, where: str) -> None:
        """A grid of ``n`` points, refused beyond :data:`MAX_POINTS` before it is built."""
        if n > MAX_POINTS:
            self.fail(
                where,
                f"a grid of {n:,} points; at most {MAX_POINTS:,} (each is evaluated for every "
                "machine, and the grid alone would take memory beyond any limit): use a coarser "
                "grid",
            )

    def string(self, table: dict, key: str, where: str, default=_MISSING, choices=None) -> str:
        value = table.get(key, default)
        loc = f"{where} {key}"
        if value is _MISSING:
            self.fail(loc, "missing required key")
        if not isinstance(value, str):
            self.fail(loc, f"expected a string, got {describe(value)}")
        if choices is not None and value not in choices:
            self.fail(loc, f"expected one of {sorted(choices)}, got {value!r}")
        return value
