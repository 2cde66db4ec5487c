"""The error sources' tolerance bands, in drawing units, as a study states them.

A study's ``[tolerances]`` table maps a source name to either a number (a
symmetric band +-t with the default distribution) or an inline table::

    delta12x = 10                                   # +-10 um
    eps15y   = { band = 20, distribution = "uniform" }
    delta23sx = { band = [-5, 8], shift = 1.0 }     # asymmetric, mean shifted
    eps34z   = { value = 3.0 }                      # measured on this machine

The guide rail's six sources may instead be profiles along the travel (the
Monte Carlo engine evaluates them where each point is scanned)::

    delta23sz = { band = 3, profile = "polynomial", degree = 3 }
    delta23sx = { band = 2, profile = "periodic", period_mm = 5.0 }
    eps23sy   = { profile = "table", table = "pitch.csv", band = 1 }

``polynomial``: a random Legendre curve of the given degree over the travel,
scaled so that it spans a uniformly random fraction of the band (so it never
leaves it); ``periodic``: ``amplitude * sin(2 pi q / period + phase)`` with a
uniform random phase and an amplitude uniform within the band's half-width;
``table``: a CSV of ``position_mm, value`` (drawing units, as measured by a laser
interferometer) interpolated linearly, optionally plus a random constant drawn
from ``band``. A table must cover the rail's whole ``travel_mm``.

For allocation, an entry may also ``lock = true`` its band (a bought-in part,
a settled drawing), bound it with ``min`` and ``max`` (half-widths, drawing
units: the tightest the process holds, the loosest worth having) and give its
own ``cost = { model = "spotts", B = 40 }`` (see :mod:`tolalloc.study.costs`).

Any entry, and any joint of the chain, may say what it is for the reviewer
(:data:`~tolalloc.study.types.NOTE_KEYS`); a source takes its joint's text for the
keys it does not set::

    eps56x = { band = 30, description = "flatness of the mounting face", drawing = "LS-2041" }

A source the table does not name is exactly zero.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from tolalloc.errors import TolallocError
from tolalloc.study.costs import CostModel, parse_cost
from tolalloc.study.csvio import read_rail_table
from tolalloc.study.reader import Reader, did_you_mean
from tolalloc.study.types import (
    DEFAULTS,
    DISTRIBUTIONS,
    NOTE_KEYS,
    PROFILES,
    StudyWarning,
    Tolerance,
)
from tolalloc.study.units import source_kind

__all__ = [
    "DEFAULTS",
    "DISTRIBUTIONS",
    "NOTE_KEYS",
    "PROFILES",
    "Tolerance",
    "parse_cost_defaults",
    "parse_tolerance",
    "parse_notes",
    "parse_tolerances",
    "unknown_source",
]
_KEYS = ("band", "value", "distribution", "coverage", "shift", "shift_fraction")
# Notes are taken out of an entry before its band is read; listed with every
# kind of entry so that an unknown key's message names them.
_ALLOCATION_KEYS = ("lock", "min", "max", "cost") + NOTE_KEYS
_SOURCE = re.compile(r"(delta|eps)(.+)([xyz])")
_PROFILE_KEYS = {"polynomial": ("degree",), "periodic": ("period_mm",), "table": ("table",)}


def _band(r: Reader, value, loc):
    if isinstance(value, list):
        if len(value) != 2:
            r.fail(
                loc, f"expected a number t (for +-t) or [lower, upper], got a list of {len(value)}"
            )
        lo, hi = (r.as_number(v, f"{loc}[{i}]") for i, v in enumerate(value))
        if not lo < hi:
            r.fail(loc, f"expected lower < upper, got [{lo}, {hi}]")
        return lo, hi
    t = r.as_number(value, loc)
    if t <= 0:
        r.fail(loc, f"expected a band greater than zero, got {t}")
    return -t, t


def parse_notes(r: Reader, table: dict, where: str) -> dict[str, str]:
    """The :data:`~tolalloc.study.types.NOTE_KEYS` a table sets (each a string)."""
    return {k: r.string(table, k, where) for k in NOTE_KEYS if k in table}


def parse_tolerance(
    r: Reader, name: str, entry, defaults: dict, rail=None, inherited=None
) -> Tolerance:
    """One ``[tolerances]`` entry; ``rail`` is the rail joint if ``name`` is its source.

    ``inherited`` holds the notes of the source's joint, for the keys the entry
    does not set.
    """
    if not isinstance(entry, dict):
        entry = {"band": entry}
    notes = (inherited or {}) | parse_notes(r, entry, f"[tolerances] {name}")
    entry = {k: v for k, v in entry.items() if k not in NOTE_KEYS}
    alloc = {k: entry[k] for k in _ALLOCATION_KEYS if k in entry}
    tol = _parse_band(r, name, {k: v for k, v in entry.items() if k not in alloc}, defaults, rail)
    tol = replace(tol, **notes)
    if not alloc:
        return tol
    if not tol.random:
        r.fail(f"[tolerances] {name}", f"{sorted(alloc)[0]!r} needs a band to allocate")
    tol = replace(tol, **_parse_allocation(r, name, alloc, defaults["costs"]))
    if tol.bound_warning is not None:
        # A drawing outside its own bounds is what a review is for: load it, say so.
        warnings.warn(
            f"{r.path}: [tolerances] {name}: {tol.bound_warning}; the allocation proposes "
            "only bands within the bounds",
            StudyWarning,
            stacklevel=2,
        )
    return tol


def _parse_allocation(r: Reader, name, alloc, costs) -> dict:
    loc = f"[tolerances] {name}"
    lock = alloc.get("lock", False)
    if not isinstance(lock, bool):
        r.fail(f"{loc}.lock", f"expected true or false, got {lock!r}")
    lo = r.number(alloc, "min", loc, None, "positive") if "min" in alloc else None
    hi = r.number(alloc, "max", loc, None, "positive") if "max" in alloc else None
    if lo is not None and hi is not None and not lo < hi:
        r.fail(f"{loc}.min", f"expected min < max, got {lo} and {hi}")
    cost = None
    if "cost" in alloc:
        cost = parse_cost(r, alloc["cost"], f"{loc}.cost", costs[source_kind(name)])
    return {"locked": lock, "min_band": lo, "max_band": hi, "cost": cost}


def _parse_band(r: Reader, name: str, entry: dict, defaults: dict, rail) -> Tolerance:
    loc = f"[tolerances] {name}"
    if entry.get("profile", "constant") != "constant":
        return _parse_profile(r, name, entry, defaults, rail)
    r.keys(entry, _KEYS + ("profile",) + _ALLOCATION_KEYS, loc)
    if "value" in entry:
        if len(entry) > 1:
            r.fail(loc, "a fixed 'value' takes no band, distribution, shift or allocation keys")
        v = r.number(entry, "value", loc)
        return Tolerance(name, v, v, value=v)
    if "band" not in entry:
        r.fail(f"{loc}.band", "missing required key (or give a fixed 'value')")
    lo, hi = _band(r, entry["band"], f"{loc}.band")
    dist = r.string(entry, "distribution", loc, defaults["distribution"], DISTRIBUTIONS)
    coverage = _coverage(r, r.number(entry, "coverage", loc, defaults["coverage"], "positive"),
                         f"{loc} coverage")  # fmt: skip
    shift = r.number(entry, "shift", loc, 0.0)
    if "shift_fraction" in entry:
        if "shift" in entry:
            r.fail(loc, "give 'shift' or 'shift_fraction', not both")
        shift = r.number(entry, "shift_fraction", loc) * 0.5 * (hi - lo)
    tol = Tolerance(name, lo, hi, dist, coverage, shift)
    if not lo < tol.process_mean < hi:
        r.fail(
            f"{loc}.shift",
            f"mean shift puts the process mean at {tol.process_mean:g}, outside [{lo:g}, {hi:g}]",
        )
    return tol


def _parse_profile(r: Reader, name, entry, defaults, rail) -> Tolerance:
    loc = f"[tolerances] {name}"
    kind = r.string(entry, "profile", loc, choices=PROFILES)
    if rail is None:
        r.fail(
            f"{loc}.profile", "only the guide rail's sources (the prismatic joint) take a profile"
        )
    extra = ("distribution", "coverage") if kind == "table" else ()
    r.keys(entry, ("profile", "band") + _PROFILE_KEYS[kind] + extra + _ALLOCATION_KEYS, loc)
    if kind == "table":
        table = _read_table(r, entry, loc, rail)
        if "band" not in entry:
            return Tolerance(name, 0.0, 0.0, profile="table", table=table)
        base = parse_tolerance(
            r, name, {k: entry[k] for k in ("band",) + extra if k in entry}, defaults
        )
        return Tolerance(
            name,
            base.lower,
            base.upper,
            base.distribution,
            base.coverage,
            profile="table",
            table=table,
        )
    if "band" not in entry:
        r.fail(f"{loc}.band", f"missing required key: a {kind} profile needs a band")
    lo, hi = _band(r, entry["band"], f"{loc}.band")
    if kind == "polynomial":
        degree = r.integer(entry, "degree", loc, 3, minimum=1)
        if degree > 12:
            r.fail(f"{loc} degree", f"expected a low order (1 to 12), got {degree}")
        return Tolerance(name, lo, hi, "uniform", profile=kind, degree=degree)
    period = r.number(entry, "period_mm", loc, check="positive")
    return Tolerance(name, lo, hi, "uniform", profile=kind, period_mm=period)


def _read_table(r: Reader, entry, loc, rail) -> np.ndarray:
    path = Path(r.path).parent / r.string(entry, "table", loc)
    try:
        return read_rail_table(path, rail.travel_mm)
    except TolallocError as exc:
        column = f"column {exc.key}: " if exc.key else ""
        r.fail(f"{loc}.table ({path})", f"{column}{exc.detail}")


def parse_tolerances(r: Reader, doc: dict, sources, rail=None, joints=None) -> dict[str, Tolerance]:
    """Tolerances by source name, validated against the chain's ``sources``.

    ``rail`` is the prismatic joint, whose sources may take profiles; ``joints``
    maps each joint's name, in chain order, to its notes (which its sources
    inherit).
    """
    joints = joints or {}
    defaults_table = r.table(doc, "defaults", "[defaults]", {})
    r.keys(defaults_table, DEFAULTS, "[defaults]")
    defaults = {
        "distribution": r.string(
            defaults_table, "distribution", "[defaults]", DEFAULTS["distribution"], DISTRIBUTIONS
        ),
        "coverage": _coverage(
            r,
            r.number(defaults_table, "coverage", "[defaults]", DEFAULTS["coverage"], "positive"),
            "[defaults] coverage",
        ),
        "costs": parse_cost_defaults(r, doc),
    }
    table = r.table(doc, "tolerances", "[tolerances]")
    known = set(sources)
    out = {}
    for name, entry in table.items():
        if name not in known:
            r.fail(f"[tolerances] {name}", unknown_source(name, sources, joints))
        on_rail = rail is not None and name in rail.sources
        joint = joints.get(_SOURCE.fullmatch(name).group(2), {})
        out[name] = parse_tolerance(r, name, entry, defaults, rail if on_rail else None, joint)
    return out


#: A band is ``coverage`` standard deviations (or a normal's truncation point): from a
#: tenth of one to a hundred, beyond which a band says nothing of its spread.
COVERAGE_RANGE = (0.1, 100.0)


def _coverage(r: Reader, value: float, loc: str) -> float:
    lo, hi = COVERAGE_RANGE
    if not lo <= value <= hi:
        r.fail(loc, f"expected a coverage from {lo:g} to {hi:g} standard deviations, got {value:g}")
    return value


def unknown_source(name: str, sources, joints=()) -> str:
    """Why ``name`` is no source: the closest source, the chain's joints and its sources.

    Parameters
    ----------
    name : str
        The name the file gives.
    sources : list of str
        The chain's sources, in model order.
    joints : iterable of str
        The chain's joint names, in order (may be empty).

    Returns
    -------
    str
        One line, for a message naming the file and the key.
    """
    text = f"unknown source {name!r}{did_you_mean(name, sources)}"
    joints = list(joints)
    if not joints:
        return f"{text}; the chain's sources are {_sample(sources)}"
    return (
        f"{text}; a source is delta or eps, a joint's name and x, y or z, and the chain's "
        f"joints are {', '.join(joints)}"
    )


def parse_cost_defaults(r: Reader, doc: dict) -> dict[str, CostModel]:
    """``[costs.linear]`` and ``[costs.angular]``: each kind's default cost model."""
    table = r.table(doc, "costs", "[costs]", {})
    r.keys(table, ("linear", "angular"), "[costs]")
    return {k: parse_cost(r, table.get(k, {}), f"[costs.{k}]") for k in ("linear", "angular")}


def _sample(sources) -> str:
    shown = ", ".join(sources[:6])
    return f"{shown}, ... ({len(sources)} in all)" if len(sources) > 6 else shown
