"""Checks of the Python API's arguments, each raising a :class:`ParameterError`
that names the parameter (the CLI translates the name to its flag).

The checks reject what would otherwise be silently reinterpreted: ``True`` as
1 sample, ``2.5`` machines, a 0 replaced by a default, a negative seed.
"""

from __future__ import annotations

import inspect
import math
import os
from collections.abc import Callable, Iterable
from numbers import Integral, Real

import numpy as np

from tolalloc.errors import ParameterError


def _is_int(value) -> bool:
    return isinstance(value, Integral) and not isinstance(value, bool)


#: The most machines (or Sobol base samples) a run may ask for: beyond it a run would take
#: years, and numpy's index arithmetic would overflow before it started.
MAX_SAMPLES = 10**12
MAX_SOBOL_N = 2**24


def positive_int(parameter: str, value) -> int:
    """``value`` as an int, which must be a whole number >= 1 (not a bool, not a float)."""
    if not _is_int(value) or value < 1:
        raise ParameterError(parameter, f"expected a positive whole number, got {value!r}")
    return int(value)


def sample_count(parameter: str, value) -> int:
    """A number of machines: a whole number from 1 to :data:`MAX_SAMPLES`."""
    value = positive_int(parameter, value)
    if value > MAX_SAMPLES:
        raise ParameterError(parameter, f"at most {MAX_SAMPLES:.0e} machines, got {value:.3g}")
    return value


def seed(parameter: str, value) -> int:
    """A random seed: a whole number >= 0 (numpy's SeedSequence takes no negative)."""
    if not _is_int(value) or value < 0:
        raise ParameterError(parameter, f"expected a whole number >= 0, got {value!r}")
    return int(value)


def power_of_two(parameter: str, value) -> int:
    """A whole number >= 2 that is a power of two (SALib's Sobol N)."""
    if not _is_int(value) or value < 2 or value & (value - 1):
        raise ParameterError(
            parameter,
            f"Sobol sampling needs a power of two (e.g. 1024, 4096), got {value!r}",
        )
    if value > MAX_SOBOL_N:
        raise ParameterError(
            parameter, f"at most 2^{MAX_SOBOL_N.bit_length() - 1} base samples, got {value:.3g}"
        )
    return int(value)


def positive_number(parameter: str, value, unit: str = "") -> float:
    """A finite real number > 0."""
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
        raise ParameterError(parameter, f"expected a positive number{unit}, got {value!r}")
    if not value > 0:
        raise ParameterError(parameter, f"expected a positive number{unit}, got {value!r}")
    return float(value)


def fraction(parameter: str, value) -> float:
    """A real number strictly between 0 and 1."""
    if isinstance(value, bool) or not isinstance(value, Real) or not 0 < value < 1:
        raise ParameterError(parameter, f"expected a fraction between 0 and 1, got {value!r}")
    return float(value)


def choice(parameter: str, value, options: Iterable[str]) -> str:
    """One of ``options``."""
    options = tuple(options)
    if not isinstance(value, str) or value not in options:
        expected = " or ".join(repr(o) for o in options)
        raise ParameterError(parameter, f"expected {expected}, got {value!r}")
    return value


def flag(parameter: str, value) -> bool:
    """A bool (numpy's too), not a truthy string."""
    if not isinstance(value, bool | np.bool_):
        raise ParameterError(parameter, f"expected True or False, got {value!r}")
    return bool(value)


def callback(parameter: str, value, arity: int = 2) -> Callable | None:
    """None or a callable that takes ``arity`` positional arguments (checked where its
    signature can be read), so that a wrong one fails before the run, not after a block."""
    if value is None:
        return None
    if not callable(value):
        raise ParameterError(parameter, f"expected a function or None, got {value!r}")
    try:
        signature = inspect.signature(value)
    except (TypeError, ValueError):  # a builtin without a readable signature
        return value
    try:
        signature.bind(*range(arity))
    except TypeError:
        raise ParameterError(
            parameter, f"expected a function of {arity} argument(s), got one of {signature}"
        ) from None
    return value


def points(parameter: str, value) -> np.ndarray:
    """Object points as a float array of shape (m, 2), m >= 1, every value finite (mm)."""
    try:
        P = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(parameter, "expected numbers x_mm, y_mm, shape (m, 2)") from None
    if P.ndim != 2 or P.shape[1] != 2 or len(P) == 0 or not np.all(np.isfinite(P)):
        raise ParameterError(
            parameter, f"expected finite x_mm, y_mm of shape (m, 2), got shape {P.shape}"
        )
    return P


def study(value, parameter: str = "study"):
    """A loaded study (what :func:`tolalloc.load_study` returns), not a path to one.

    Checked by what the analyses use (``model``, ``field_mm``, ``tolerances``),
    so that this base module imports nothing of ``study/``.
    """
    if not all(hasattr(value, a) for a in ("model", "field_mm", "tolerances")):
        hint = " (load it with tolalloc.load_study(path))" if isinstance(value, str) else ""
        raise ParameterError(parameter, f"expected a Study{hint}, got {type(value).__name__}")
    return value


#: Units of a memory size: ``512M``, ``2G``, ``1.5GB``, ``2GiB`` (powers of 1024 all).
_MEMORY_UNITS = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}
#: The smallest memory limit taken: the interpreter and numpy alone are near this.
MIN_MEMORY = 2**27


def default_memory() -> int:
    """A quarter of this machine's physical memory, bytes (2 GiB where it cannot be read)."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        total = 8 * 2**30
    return max(MIN_MEMORY, int(total) // 4)


def format_bytes(n: float, up: bool = False) -> str:
    """``n`` bytes as ``"1.5 GiB"``, ``"200 MiB"`` (3 digits); ``up``: rounded up, so that a
    size quoted as enough is (a need of 344.4 MiB is "345 MiB", not "344 MiB")."""
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            value = n / size
            if up:
                step = 10.0 ** (math.floor(math.log10(value)) - 2)
                value = math.ceil(round(value / step, 9)) * step
            return f"{value:.3g} {unit}" if value < 999.5 else f"{value:.0f} {unit}"
    return f"{math.ceil(n) if up else int(n)} B"


def memory(parameter: str, value) -> int:
    """A memory limit in bytes: None (:func:`default_memory`), a whole number of
    bytes, or a string ``"512M"``, ``"2G"``, ``"1.5GiB"`` (K, M, G, T: powers of 1024);
    at least :data:`MIN_MEMORY`."""
    if value is None:
        return default_memory()
    if isinstance(value, str):
        text = value.strip().upper().removesuffix("B").removesuffix("I")
        unit = text[-1:] if text[-1:] in _MEMORY_UNITS else ""
        try:
            number = float(text[: len(text) - len(unit)])
        except ValueError:
            number = float("nan")
        if not math.isfinite(number) or number <= 0:
            raise ParameterError(
                parameter, f"expected a size such as 512M, 2G or a number of bytes, got {value!r}"
            )
        value = int(number * _MEMORY_UNITS[unit])
    elif not _is_int(value) or value < 1:
        raise ParameterError(
            parameter, f"expected bytes (a whole number) or a size such as '2G', got {value!r}"
        )
    if value < MIN_MEMORY:
        raise ParameterError(
            parameter, f"at least {format_bytes(MIN_MEMORY)}, got {format_bytes(value)}"
        )
    return int(value)
