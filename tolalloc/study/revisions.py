"""Drawing revisions: a study written back with new bands, and the difference
between two revisions. The new file keeps the parent's comments and layout."""

from __future__ import annotations

import datetime as dt
import os
import re
from pathlib import Path

import pandas as pd
import tomlkit

from tolalloc.files import write_atomic
from tolalloc.study.loader import REVISION_KEYS
from tolalloc.study.steps import decimals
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


def revision_text(result, out: Path) -> str:
    """The next revision of ``result.parent`` with the allocated bands, as TOML text."""
    parent = result.parent
    doc = tomlkit.parse(parent.path.read_text())
    rev = next_revision(parent.revision)
    base = re.sub(r"_rev[A-Za-z0-9.]+$", "", parent.name)
    doc["study"]["name"] = f"{base}_rev{rev}"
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
        "verified_yield": result.verified_yield,
        "yield_ci": list(result.yield_ci),
        "samples": result.samples,
        "seed": result.seed,
        "surrogate_scale": result.surrogate_scale,
        "tolalloc_version": __version__,
    }
    assert set(values) == set(REVISION_KEYS)  # one list: what is written is what loads
    for k in REVISION_KEYS:
        rec[k] = values[k]
    return rec


def write_revision(result, out) -> Path:
    """Write the next revision to ``out``; an existing file is never overwritten."""
    out = Path(out)
    return write_atomic(out, revision_text(result, out), overwrite=False)


def diff(a, b) -> pd.DataFrame:
    """Source by source, what changed from study ``a`` to study ``b``.

    Returns
    -------
    DataFrame
        ``name``, ``unit``, ``old_band``, ``new_band`` (half-widths, drawing units;
        None where a revision has no band), ``change``, ``old_cost``, ``new_cost``,
        ``cost_change``; ``attrs`` holds the totals.
    """
    rows = []
    for name in [s for s in b.sources if s in a.tolerances or s in b.tolerances]:
        old, new = _band(a, name), _band(b, name)
        old_cost = None if old is None else float(a.cost_of(name).value(old))
        new_cost = None if new is None else float(b.cost_of(name).value(new))
        rows.append(
            {
                "name": name,
                "unit": b.drawing_units(name),
                "old_band": old,
                "new_band": new,
                "change": _change(old, new),
                "old_cost": old_cost,
                "new_cost": new_cost,
                "cost_change": None
                if old_cost is None or new_cost is None
                else new_cost - old_cost,
            }
        )
    df = pd.DataFrame(rows)
    # A source only one side has costs nothing on the other (pandas holds its None as NaN).
    costs = {c: float(df[c].sum(skipna=True)) for c in ("old_cost", "new_cost")}
    df.attrs = {
        "old": str(a.path),
        "new": str(b.path),
        "old_revision": a.revision,
        "new_revision": b.revision,
    } | costs
    return df


def _band(study, name):
    tol = study.tolerances.get(name)
    return tol.half_width if tol is not None and tol.random else None


def _change(old, new):
    if old is None and new is None:  # a fixed value (or none) on both sides: no band to change
        return "same"
    if old is None or new is None:
        return "added" if old is None else "removed"
    if abs(new - old) <= 1e-12 * max(abs(old), 1.0):
        return "same"
    return "tighter" if new < old else "looser"
