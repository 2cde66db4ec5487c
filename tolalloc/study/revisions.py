"""Drawing revisions: a study written back with new bands, and the difference
between two revisions. The new file keeps the parent's comments and layout, takes
the next revision letter that no sibling uses (two children of B are C and D),
and records its parent's SHA-256, which the diff and the review check."""

from __future__ import annotations

import datetime as dt
import os
import re
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import tomlkit

from tolalloc.errors import ParameterError
from tolalloc.files import check_output_path, write_atomic
from tolalloc.study import units as u
from tolalloc.study.loader import REVISION_KEYS
from tolalloc.study.steps import decimals
from tolalloc.study.types import NOTE_KEYS
from tolalloc.study.units import source_kind
from tolalloc.version import __version__


def next_revision(rev: str) -> str:
    """A -> B, Z -> AA, 7 -> 8, anything else -> rev.1."""
    if rev.isdigit():
        return str(int(rev) + 1)
    if re.fullmatch(r"[A-Z]+", rev):
        letters = list(rev)
        i = len(letters) - 1
        while i >= 0 and letters[i] == "Z":
            letters[i] = "A"
            i -= 1
        return (
            ("A" + "".join(letters))
            if i < 0
            else "".join(letters[:i]) + chr(ord(letters[i]) + 1) + "".join(letters[i + 1 :])
        )
    return f"{rev}.1"


def base_name(name: str, revision: str) -> str:
    """A study's name without its revision suffix: ``paper_revC`` of revision C is
    ``paper``. Only the study's own revision is a suffix, so that ``scanner_review`` (of
    revision A) is a name of its own, not revision "iew" of ``scanner``."""
    suffix = f"_rev{revision}"
    return name[: -len(suffix)] if name.endswith(suffix) and len(name) > len(suffix) else name


def revision_target(parent, out) -> tuple[Path, str]:
    """Where the next revision of ``parent`` is written, and its revision name.

    Cheap (it reads study headers, computes nothing), so callers check it before
    a long allocation; :func:`write_revision` chooses again when it writes, so a
    sibling written meanwhile is not duplicated.

    Parameters
    ----------
    parent : Study
        The study allocated.
    out : str or path-like
        The revision's file, or a folder written with a trailing ``/`` (it need
        not exist): the file is then ``<base>_rev<R>.toml`` in it.

    Returns
    -------
    (Path, str)
        The file and the revision ``R``: the first of ``next_revision(parent.revision)``,
        its successors, ... that no study of the same base name in the output folder
        or the parent's folder uses (nor, for a folder, a file of that name), so two
        children of one parent get different names (C, then D).

    Raises
    ------
    ParameterError
        ``out`` names an existing file (a revision is never overwritten), or an
        existing folder without the trailing ``/`` (a slip is not taken as a folder).
    """
    if not isinstance(out, str | os.PathLike):
        raise ParameterError("out", f"expected a file or folder path, got {out!r}")
    folder_given = os.fspath(out).endswith(("/", os.sep))
    out = Path(out)
    if not folder_given:
        if _is_dir(out):
            raise ParameterError(
                "out",
                f"{str(out)!r} is a folder; give a file name, or {str(out) + '/'!r} to "
                "write <name>_rev<R>.toml in it",
            )
        check_output_path(out, overwrite=False, parameter="out")  # before reading siblings
    folder = out if folder_given else out.parent
    base = base_name(parent.name, parent.revision)
    try:
        taken = {parent.revision} | _revisions_of(base, {folder, parent.path.parent})
        rev = next_revision(parent.revision)
        while rev in taken or (folder_given and (folder / f"{base}_rev{rev}.toml").exists()):
            rev = next_revision(rev)
    except OSError as exc:
        raise ParameterError("out", f"cannot use {str(out)!r}: {exc.strerror}") from None
    path = folder / f"{base}_rev{rev}.toml" if folder_given else out
    return check_output_path(path, overwrite=False, parameter="out"), rev


def _is_dir(path: Path) -> bool:
    try:
        return path.is_dir()
    except OSError:  # a name too long, say: check_output_path says so
        return False


def _revisions_of(base: str, folders) -> set[str]:
    """The revisions used by the studies named ``base`` (or ``base_rev...``) in ``folders``."""
    taken = set()
    for folder in folders:
        for path in sorted(folder.glob("*.toml")) if _is_dir(folder) else ():
            try:
                meta = tomllib.loads(path.read_text(encoding="utf-8")).get("study", {})
            except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
                continue  # not a study: it takes no name
            if not isinstance(meta, dict):
                continue
            revision = str(meta.get("revision", "A"))
            if base_name(str(meta.get("name", "")), revision) == base:
                taken.add(revision)
    return taken


def revision_text(result, out: Path, revision: str | None = None) -> str:
    """The next revision of ``result.parent`` with the allocated bands, as TOML text.

    ``revision`` names it (default ``next_revision`` of the parent's; see
    :func:`revision_target` for a name no sibling has).
    """
    parent = result.parent
    doc = tomlkit.parse(parent.path.read_text())
    rev = next_revision(parent.revision) if revision is None else revision
    doc["study"]["name"] = f"{base_name(parent.name, parent.revision)}_rev{rev}"
    doc["study"]["revision"] = rev
    doc["study"]["parent"] = os.path.relpath(parent.path.resolve(), out.resolve().parent)
    doc["budget"]["x_px"], doc["budget"]["y_px"] = result.budget_px
    doc["budget"]["yield"] = result.yield_target
    tolerances = doc["tolerances"]
    for name, t in result.tolerances.items():
        _set_band(tolerances, name, parent.tolerances[name], t)
    for name in tolerances:
        entry = tolerances[name]
        if (
            isinstance(entry, dict) and "table" in entry
        ):  # keep table paths valid from the new folder
            table = (parent.path.parent / str(entry["table"])).resolve()
            entry["table"] = os.path.relpath(table, out.resolve().parent)
    doc["revision"] = _record(result, parent)
    return tomlkit.dumps(doc)


def _set_band(tolerances, name, tol, t):
    """Write half-width ``t`` about the band's centre (an asymmetric band keeps its centre)."""
    if t == tol.half_width:
        return  # unchanged: the parent's text stands as written
    centre = 0.5 * (tol.lower + tol.upper)
    # t is on a drawing step and the limits have few decimals: write them with
    # those decimals, not with the float noise of centre - t.
    places = max(decimals(t), decimals(tol.lower) + 1, decimals(tol.upper) + 1)
    band = t if centre == 0 else [round(centre - t, places), round(centre + t, places)]
    entry = tolerances[name]
    if not isinstance(entry, dict):
        tolerances[name] = band
        return
    entry["band"] = band
    if "shift_fraction" in entry:
        # The allocation verified the process shift in drawing units; a fraction
        # of the new band would move it. Write the shift that was verified
        # (to 12 decimals: fraction x half-band carries float noise).
        del entry["shift_fraction"]
        entry["shift"] = round(tol.shift, 12)


def _record(result, parent):
    rec = tomlkit.table()
    rec.add(tomlkit.comment("written by tolalloc allocate: how this revision was obtained"))
    values = {
        "parent_revision": parent.revision,
        "parent_sha256": parent.sha256,
        "date": dt.date.today().isoformat(),
        "method": result.method,
        "budget_x_px": result.budget_px[0],
        "budget_y_px": result.budget_px[1],
        "yield_target": result.yield_target,
        "cost": round(result.cost, 6),
        "status": result.status,  # "unverified": the final run did not decide it meets the target
        "verified_yield": result.verified_yield,
        "yield_ci": list(result.yield_ci),
        "samples": result.samples,
        "verified_samples": result.verified_samples,
        "verdict_ci": list(result.verdict_ci),
        "seed": result.seed,
        # a string: derived seeds use all 64 bits, beyond TOML's signed integers
        "verified_seed": "" if result.verified_seed is None else str(result.verified_seed),
        "surrogate_scale": result.surrogate_scale,
        "tolalloc_version": __version__,
    }
    assert set(values) == set(REVISION_KEYS)  # one list: what is written is what loads
    for k in REVISION_KEYS:
        rec[k] = values[k]
    return rec


def write_revision(result, out) -> Path:
    """Write the next revision of ``result.parent``; an existing file is never overwritten.

    Parameters
    ----------
    result : AllocationResult
        The allocation (its ``parent`` is the study allocated).
    out : str or path-like
        The file, or a folder ending in ``/`` to write ``<base>_rev<R>.toml`` in
        (:func:`revision_target`).

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    ParameterError
        ``result`` is not an allocation, or ``out`` is refused (:func:`revision_target`).
    """
    if getattr(result, "parent", None) is None or not hasattr(result, "tolerances"):
        raise ParameterError("result", f"expected an AllocationResult, got {type(result).__name__}")
    path, rev = revision_target(result.parent, out)
    return write_atomic(path, revision_text(result, path, rev), overwrite=False)


#: What :func:`diff` compares of a source besides its half-width: attribute and label.
#: Values in drawing units are compared in the new study's units.
COMPARED = (
    ("centre", "centre"),
    ("distribution", "distribution"),
    ("coverage", "coverage"),
    ("shift", "shift"),
    ("profile", "profile"),
    ("locked", "lock"),
    ("min_band", "min"),
    ("max_band", "max"),
)
_IN_UNITS = ("centre", "shift", "min_band", "max_band")
#: The values of :func:`diff`'s ``change``, in the order its counts are given.
CHANGES = ("added", "removed", "tighter", "looser", "changed", "same")


def diff(a, b, check: bool = True) -> pd.DataFrame:
    """Source by source, what changed from study ``a`` to study ``b``.

    Every source that has a tolerance in either study, or is a source of only one
    of the two chains (two different machines), is listed: in ``b``'s chain order,
    then ``a``'s sources that ``b`` lacks.

    Parameters
    ----------
    a, b : Study
        The earlier and the later revision (or any two studies).
    check : bool
        When ``b``'s parent is ``a``'s file, check the SHA-256 ``b`` recorded of it
        (:func:`~tolalloc.study.loader.check_parent`, which warns when it changed).

    Returns
    -------
    DataFrame
        One row per source: ``name``, ``unit`` (``b``'s, else ``a``'s), ``old_band``,
        ``new_band`` (half-widths in that unit; None where a study has no band),
        ``change`` (``added``, ``removed``, ``tighter``, ``looser``, ``changed``: the
        band is the same but something else differs, or ``same``), ``details``
        (what else changed, ``"centre 0 -> 1.5; lock false -> true"``; "" when
        nothing), ``old_cost``, ``new_cost``, ``cost_change`` (each study's cost
        unit; a side without a band costs 0, so no value is ever NaN). ``attrs``:
        ``old``, ``new``, ``old_revision``, ``new_revision``, ``old_cost``,
        ``new_cost`` (:meth:`Study.cost`), ``counts`` (rows per change, in the order of
        :data:`CHANGES`, only those that occur) and
        ``parent_check`` (the warning, or None).
    """
    names = list(b.sources) + [s for s in a.sources if s not in b.sources]
    rows = [_row(a, b, n) for n in names]
    rows = [r for r in rows if r is not None]
    columns = ["name", "unit", "old_band", "new_band", "change", "details"]
    columns += ["old_cost", "new_cost", "cost_change"]
    df = pd.DataFrame(rows, columns=columns)
    for c in ("old_band", "new_band"):  # None stays None (pandas would make it NaN)
        df[c] = pd.Series([r[c] for r in rows], dtype=object, index=df.index)
    message = None
    if check and b.parent_path is not None and _same_file(b.parent_path, a.path):
        from tolalloc.study.loader import check_parent

        message = check_parent(b)[1]
    df.attrs = {
        "old": str(a.path),
        "new": str(b.path),
        "old_revision": a.revision,
        "new_revision": b.revision,
        "old_cost": a.cost(),
        "new_cost": b.cost(),
        "counts": {k: int((df.change == k).sum()) for k in CHANGES if (df.change == k).any()},
        "parent_check": message,
    }
    return df


def _same_file(p, q) -> bool:
    try:
        return Path(p).resolve() == Path(q).resolve()
    except OSError:
        return False


def _row(a, b, name):
    """One source's row of :func:`diff`, or None when neither study gives it a band or value."""
    in_a, in_b = name in a.sources, name in b.sources
    ta = a.tolerances.get(name) if in_a else None
    tb = b.tolerances.get(name) if in_b else None
    if ta is None and tb is None and in_a and in_b:
        return None  # exactly zero in both
    kind = source_kind(name)  # a source of one machine only has the other's unit of its kind
    unit = b.units[kind] if in_b else a.units[kind]
    # a's numbers in b's unit, when the two drawings use different units
    k = u.factor(a.units[kind], kind) / u.factor(unit, kind)
    old, new = _band(ta), _band(tb)
    old_cost = 0.0 if old is None else float(a.cost_of(name).value(old))
    new_cost = 0.0 if new is None else float(b.cost_of(name).value(new))
    old = None if old is None else old * k
    if not in_a or not in_b:
        change = "added" if not in_a else "removed"
        details = ["not a source of the " + ("old" if not in_a else "new") + " machine"]
    else:
        details = [] if ta is None or tb is None else _details(a, b, name, ta, tb, k)
        if a.drawing_units(name) != unit:
            details.append(f"unit {a.drawing_units(name)} -> {unit}")
        change = _change(old, new)
        if change == "same" and details:
            change = "changed"
    return {
        "name": name,
        "unit": unit,
        "old_band": old,
        "new_band": new,
        "change": change,
        "details": "; ".join(details),
        "old_cost": old_cost,
        "new_cost": new_cost,
        "cost_change": _change_of(old_cost, new_cost),
    }


def _change_of(old: float, new: float) -> float:
    """``new - old``, 0 where it is rounding (a band redrawn in other units prices at
    ``B / T`` computed in each unit: +5.6e-17 for no change)."""
    change = new - old
    return 0.0 if abs(change) <= 1e-12 * max(abs(old), abs(new)) else change


def _details(a, b, name, ta, tb, k):
    """What differs between two tolerances of a source besides the half-width."""
    out = []
    for attr, label in COMPARED:
        x, y = getattr(ta, attr), getattr(tb, attr)
        if attr in _IN_UNITS and x is not None:
            x = x * k
        if not _equal(x, y):
            out.append(f"{label} {_text(x)} -> {_text(y)}")
    out += _profile_details(ta, tb, k)
    ca, cb = a.cost_of(name), b.cost_of(name)
    if not _same_cost(ca, cb, k, (ta.half_width, tb.half_width / k)):
        ua, ub = a.drawing_units(name), b.drawing_units(name)
        per = (f" per {ua}", f" per {ub}") if ua != ub else ("", "")  # its B is per unit
        out.append(f"cost {_cost_text(ca)}{per[0]} -> {_cost_text(cb)}{per[1]}")
    for key in NOTE_KEYS:  # the drawing a band is on is what the engineer changes
        x, y = getattr(ta, key), getattr(tb, key)
        if x != y:
            out.append(f"{key} {_quoted(x)} -> {_quoted(y)}")
    return out


def _profile_details(ta, tb, k) -> list[str]:
    """A rail profile's own parameters, when both studies give the source that profile:
    a series' degree, a period, a table's positions and values (``k``: a's unit in b's)."""
    if ta.profile != tb.profile:
        return []  # listed as "profile" already
    if ta.profile == "polynomial" and ta.degree != tb.degree:
        return [f"degree {ta.degree} -> {tb.degree}"]
    if ta.profile == "periodic" and not _equal(ta.period_mm, tb.period_mm):
        return [f"period_mm {ta.period_mm:g} -> {tb.period_mm:g}"]
    if ta.profile == "table" and ta.table is not None and tb.table is not None:
        old = np.column_stack([ta.table[:, 0], ta.table[:, 1] * k])
        if old.shape != tb.table.shape or not np.allclose(old, tb.table, rtol=1e-12, atol=0.0):
            return [f"table of {len(old)} -> {len(tb.table)} positions, other values"]
    return []


def _same_cost(ca, cb, k, bands) -> bool:
    """Whether two cost models price the same: equal, or equal once a's drawing unit is b's
    (``k`` of b's units per a's), at each half-width of ``bands`` (a's units)."""
    if ca == cb and k == 1.0:
        return True
    return all(_equal(float(ca.value(t)), float(cb.value(t * k))) for t in bands if t > 0)


def _quoted(v) -> str:
    return "none" if v is None else f'"{v}"'


def _equal(x, y) -> bool:
    if isinstance(x, float) and isinstance(y, float):
        return abs(x - y) <= 1e-12 * max(abs(x), abs(y), 1.0)
    return x == y


def _text(v) -> str:
    if v is None:
        return "none"
    if isinstance(v, bool):
        return "true" if v else "false"
    return f"{v:g}" if isinstance(v, float | int) else str(v)


def _cost_text(c) -> str:
    """A cost model as it would be written, only its parameters that matter."""
    keys = {"reciprocal": "AB", "spotts": "AB", "sutherland": "ABk", "exponential": "ABm"}
    args = ", ".join(f"{key} = {getattr(c, key):g}" for key in keys[c.model])
    weight = f", weight = {c.weight:g}" if c.weight != 1.0 else ""
    return f"{c.model}({args}{weight})"


def _band(tol):
    return tol.half_width if tol is not None and tol.random else None


def _change(old, new):
    if old is None and new is None:  # a fixed value (or none) on both sides: no band to change
        return "same"
    if old is None or new is None:
        return "added" if old is None else "removed"
    if abs(new - old) <= 1e-12 * max(abs(old), 1.0):
        return "same"
    return "tighter" if new < old else "looser"
