"""Revision files: a written revision reloads as the study the allocation verified
(asymmetric bands keep their centre, shifts stay where they were verified), bands
carry their step's decimals, untouched entries keep the parent's text, and the
``[revision]`` record is the one list of keys the loader accepts; children get
names no sibling has, the parent's hash is checked, and the diff names every added,
removed and changed source (two machines, other units) with no NaN."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomlkit
from test_allocation import B_COST, ONE_POINT

import tolalloc
from tolalloc.analysis.allocation import allocate
from tolalloc.analysis.stacks import stacks
from tolalloc.study.loader import REVISION_KEYS
from tolalloc.study.revisions import _set_band, write_revision
from tolalloc.study.types import Tolerance

ENTRIES = {
    "delta12x": "{ band = 10 }",
    "delta56x": "{ band = [-5, 8] }",  # asymmetric: centre 1.5
    "eps15y": "{ band = 10, shift_fraction = 0.2 }",  # process shifted by 2 arcsec
    "eps12z": "{ band = [-4, 12], shift = -1.0 }",
    "eps56y": "{ band = 10 }",
}


@pytest.fixture
def allocated(with_tolerances, tmp_path):
    body = "".join(
        f'{s} = {e[:-2]}, cost = {{ model = "sutherland", B = {B_COST[s]}, k = 1.5 }} }}\n'
        for s, e in ENTRIES.items()
    )
    study = with_tolerances(body, replace=ONE_POINT)
    result = allocate(study, 0.8, 0.8, 0.99, "rss", samples=4096, seed=4)
    return result, tolalloc.load_study(write_revision(result, tmp_path / "revB.toml"))


def test_a_revision_reloads_as_the_study_that_was_verified(allocated):
    result, rev = allocated
    verified = result.study
    for name in ENTRIES:
        a, b = verified.tolerances[name], rev.tolerances[name]
        assert (b.lower, b.upper, b.shift) == pytest.approx((a.lower, a.upper, a.shift)), name
        assert b.half_width == pytest.approx(result.tolerances[name])
    d56 = rev.tolerances["delta56x"]
    assert d56.half_width != 6.5 and (d56.lower + d56.upper) / 2 == pytest.approx(1.5)
    assert rev.tolerances["eps15y"].shift == pytest.approx(2.0)
    for key in ("wc_px", "rss_px"):
        np.testing.assert_allclose(stacks(rev)[key], stacks(verified)[key], rtol=1e-12)
    a = tolalloc.simulate(verified, 4096, seed=11)
    b = tolalloc.simulate(rev, 4096, seed=11)
    assert a.yield_ == b.yield_
    assert a.quantiles == b.quantiles


def test_changed_limits_are_written_with_their_decimals():
    """0.1 + 0.21 is 0.31000000000000005 in binary; the file says 0.31."""
    doc = tomlkit.parse(
        "a = { band = [-0.1, 0.3] }\nb = 0.5\nc = { band = [-5, 8] }\n"
        "d = { band = [-5, 8] }\ne = { band = [-0.25, 0.5] }\nf = { band = [-0.5, 0.25] }\n"
    )
    _set_band(doc, "a", Tolerance("a", -0.1, 0.3), 0.21)
    _set_band(doc, "b", Tolerance("b", -0.5, 0.5), 0.07)
    _set_band(doc, "c", Tolerance("c", -5.0, 8.0), 6.53)
    _set_band(doc, "d", Tolerance("d", -5.0, 8.0), 6.0)  # the centre's half needs a decimal
    _set_band(doc, "e", Tolerance("e", -0.25, 0.5), 0.2)  # centre 0.125: three
    _set_band(doc, "f", Tolerance("f", -0.5, 0.25), 0.2)  # centre -0.125: three
    back = tomllib.loads(tomlkit.dumps(doc))
    assert back == {
        "a": {"band": [-0.11, 0.31]},
        "b": 0.07,
        "c": {"band": [-5.03, 8.03]},
        "d": {"band": [-4.5, 7.5]},
        "e": {"band": [-0.075, 0.325]},
        "f": {"band": [-0.325, 0.075]},
    }
    assert "0000" not in tomlkit.dumps(doc)


def test_untouched_entries_keep_the_parents_text(paper, tmp_path):
    result = allocate(paper, 1.0, 1.2, 0.99, samples=2048, seed=5)
    text = write_revision(result, tmp_path / "revB.toml").read_text()
    for line in paper.path.read_text().splitlines():
        if "lock = true" in line:
            assert line in text
    record = tomllib.loads(text)["revision"]
    assert list(record) == list(REVISION_KEYS)
    rev = tolalloc.load_study(tmp_path / "revB.toml")
    assert rev.record["cost"] == pytest.approx(result.cost, abs=1e-6)
    assert rev.record["samples"] == 2048 and rev.record["seed"] == 5
    assert (rev.record["budget_x_px"], rev.record["budget_y_px"]) == (1.0, 1.2)
    assert (rev.budget.x_px, rev.budget.y_px, rev.budget.yield_target) == (1.0, 1.2, 0.99)
    assert rev.record["method"] == "rss" and rev.record["parent_revision"] == "A"
    assert rev.record["surrogate_scale"] == result.surrogate_scale
    assert rev.record["verified_yield"] == result.verified_yield
    assert rev.record["yield_ci"] == pytest.approx(list(result.yield_ci))
    assert not hasattr(rev, "document")  # the parsed document is not kept


COSTS = ["old_cost", "new_cost", "cost_change"]


def test_diff_lists_every_change_with_its_cost(with_tolerances):
    from tolalloc.study.revisions import diff

    a = with_tolerances(
        "delta12x = 10\neps15y = 20\ndelta56x = 5\neps56y = { value = 2 }\n", "a.toml"
    )
    b = with_tolerances("delta12x = 8\neps15y = 25\neps56y = 3\ndelta15x = 10.0\n", "b.toml")
    df = diff(a, b).set_index("name")
    assert set(df.index) == {"delta12x", "eps15y", "delta56x", "eps56y", "delta15x"}
    assert df.loc["delta12x", "change"] == "tighter" and df.loc["eps15y", "change"] == "looser"
    assert df.loc["delta56x", "change"] == "removed" and df.loc["eps56y", "change"] == "added"
    assert df.loc["delta15x", "change"] == "added"
    assert df.loc["delta12x", "unit"] == "um" and df.loc["eps15y", "unit"] == "arcsec"
    # The paper study's default costs: 10 / T for both kinds; no band costs nothing.
    assert df.loc["delta12x", "old_cost"] == pytest.approx(1.0)
    assert df.loc["delta12x", "new_cost"] == pytest.approx(1.25)
    assert df.loc["delta12x", "cost_change"] == pytest.approx(0.25)
    assert df.loc["eps15y", "cost_change"] == pytest.approx(10 / 25 - 10 / 20)
    assert df.loc["delta56x", COSTS].tolist() == pytest.approx([2.0, 0.0, -2.0])
    assert df.loc["eps56y", COSTS].tolist() == pytest.approx([0.0, 10 / 3, 10 / 3])
    assert df.loc["delta56x", "new_band"] is None and df.loc["eps56y", "old_band"] is None
    assert not df[COSTS].isna().any(axis=None)
    attrs = diff(a, b).attrs
    assert attrs["old_cost"] == pytest.approx(1.0 + 0.5 + 2.0)
    assert attrs["new_cost"] == pytest.approx(1.25 + 0.4 + 10 / 3 + 1.0)
    assert attrs["new_cost"] - attrs["old_cost"] == pytest.approx(df.cost_change.sum())
    assert (attrs["old_revision"], attrs["new_revision"]) == ("A", "A")
    assert attrs["old"].endswith("a.toml") and attrs["new"].endswith("b.toml")
    assert attrs["counts"] == {"tighter": 1, "looser": 1, "removed": 1, "added": 2}
    same = diff(a, a).set_index("name")
    assert (same.change == "same").all() and len(same) == 4 and not same.details.any()


def test_diff_sees_centre_distribution_lock_bounds_and_cost(with_tolerances):
    """A band of the same half-width can still change: each attribute is named."""
    from tolalloc.study.revisions import diff

    a = with_tolerances(
        "delta12x = { band = [-5, 8] }\neps15y = 20\ndelta56x = { band = 5, min = 1 }\n"
        "eps56y = { value = 2 }\ndelta15x = 10\n",
        "a.toml",
    )
    b = with_tolerances(
        'delta12x = { band = [-4, 9], distribution = "uniform" }\n'
        "eps15y = { band = 20, lock = true }\ndelta56x = { band = 5, min = 2, max = 9 }\n"
        'eps56y = { value = 3 }\ndelta15x = { band = 10, cost = { model = "spotts", B = 400 } }\n',
        "b.toml",
    )
    df = diff(a, b).set_index("name")
    assert (df.change == "changed").all(), df.change
    assert df.loc["delta12x", "details"] == "centre 1.5 -> 2.5; distribution normal -> uniform"
    assert df.loc["eps15y", "details"] == "lock false -> true"
    assert df.loc["delta56x", "details"] == "min 1 -> 2; max none -> 9"
    assert df.loc["eps56y", "details"] == "centre 2 -> 3"  # a fixed value
    assert (
        df.loc["delta15x", "details"] == "cost reciprocal(A = 0, B = 10) -> spotts(A = 0, B = 400)"
    )
    assert df.loc["delta15x", COSTS].tolist() == pytest.approx([1.0, 4.0, 3.0])
    assert (df.loc[["delta12x", "eps15y", "delta56x", "eps56y"], "cost_change"] == 0).all()


def test_diff_sees_a_rail_profiles_own_parameters(with_tolerances, tmp_path):
    """A period, a series' degree and a table's values change the machine: they once
    compared 'same'."""
    from tolalloc.study.revisions import diff

    rows = "position_mm,value\n-150,0\n0,{mid}\n150,1\n"
    (tmp_path / "t1.csv").write_text(rows.format(mid=2.0))
    (tmp_path / "t2.csv").write_text(rows.format(mid=2.5))
    (tmp_path / "t3.csv").write_text(rows.format(mid=2.0))  # another file, the same table
    entries = (
        'delta23sx = {{ band = 5, profile = "periodic", period_mm = {p} }}\n'
        'delta23sy = {{ band = 3, profile = "polynomial", degree = {d} }}\n'
        'eps23sy = {{ profile = "table", table = "{t}", band = 1 }}\n'
        'eps23sz = {{ profile = "table", table = "{u}" }}\n'
    )
    a = with_tolerances(entries.format(p=10, d=3, t="t1.csv", u="t1.csv"), "a.toml")
    b = with_tolerances(entries.format(p=12.5, d=5, t="t2.csv", u="t3.csv"), "b.toml")
    assert a.path.parent == tmp_path
    df = diff(a, b).set_index("name")
    assert df.loc["delta23sx", "details"] == "period_mm 10 -> 12.5"
    assert df.loc["delta23sy", "details"] == "degree 3 -> 5"
    assert df.loc["eps23sy", "details"] == "table of 3 -> 3 positions, other values"
    assert (df.loc[["delta23sx", "delta23sy", "eps23sy"], "change"] == "changed").all()
    assert df.loc["eps23sz", "change"] == "same"
    assert (diff(a, a).change == "same").all()
    # a table is compared by its values to rounding, in the new study's unit
    (tmp_path / "t4.csv").write_text(rows.format(mid=2.000000002))  # 1e-9 apart: a change
    near = with_tolerances(entries.format(p=10, d=3, t="t4.csv", u="t1.csv"), "n.toml")
    assert diff(a, near).set_index("name").loc["eps23sy", "change"] == "changed"
    (tmp_path / "deg.csv").write_text(rows.format(mid=2.0 / 3600).replace(",1\n", f",{1 / 3600}\n"))
    in_deg = with_tolerances(
        entries.format(p=10, d=3, t="deg.csv", u="t1.csv").replace("band = 1 ", "band = 0.0002 "),
        "deg.toml",
        replace=[('angular = "arcsec"', 'angular = "deg"')],
    )
    row = diff(a, in_deg).set_index("name").loc["eps23sy"]
    assert "table" not in row.details, row.details  # the same table, drawn in degrees


def test_diff_names_a_moved_drawing_and_not_a_cost_redrawn_in_other_units(with_tolerances):
    """Which drawing a band is on is part of the loop: a changed drawing, description or note
    is listed (they were reported "same"); the same cost written in um instead of mm
    (B = 0.01 mm against B = 10 um, reciprocal) is not a cost change (it was listed)."""
    from tolalloc.study.revisions import diff

    cost_mm = ', cost = { model = "reciprocal", B = 0.01 }'
    a = with_tolerances(
        f'delta12x = {{ band = 0.01, drawing = "LS-1200"{cost_mm} }}\n'
        'eps15y = { band = 20, description = "flatness of the face" }\n'
        'delta56x = { band = 0.005, note = "shimmed" }\n',
        "a.toml",
        replace=[('linear = "um"', 'linear = "mm"')],
    )
    b = with_tolerances(
        'delta12x = { band = 10, drawing = "LS-1201", cost = { model = "reciprocal", B = 10 } }\n'
        'eps15y = { band = 20, description = "parallelism of the face" }\n'
        "delta56x = 5\n",
        "b.toml",
    )
    df = diff(a, b, check=False).set_index("name")
    assert df.loc["delta12x", "details"] == 'drawing "LS-1200" -> "LS-1201"; unit mm -> um'
    assert df.loc["delta12x", "cost_change"] == 0.0
    c = with_tolerances(
        'eps15y = { band = 0.008, cost = { model = "reciprocal", B = 0.003 } }\n',
        "c.toml",
        replace=[('angular = "arcsec"', 'angular = "deg"')],
    )
    d = with_tolerances('eps15y = { band = 28.8, cost = { model = "reciprocal", B = 10.8 } }\n')
    row = diff(c, d, check=False).set_index("name").loc["eps15y"]
    assert row.old_cost != row.new_cost  # 0.375 in deg, 0.375 + 5.6e-17 in arcsec
    assert row.cost_change == 0.0 and row.details == "unit deg -> arcsec"  # was +5.6e-17
    assert df.loc["eps15y", "details"] == (
        'description "flatness of the face" -> "parallelism of the face"'
    )
    # the default B = 10 per drawing unit is a real change once the unit is: 10/0.005 -> 10/5
    assert df.loc["delta56x", "details"] == (
        "cost reciprocal(A = 0, B = 10) per mm -> reciprocal(A = 0, B = 10) per um; "
        'note "shimmed" -> none; unit mm -> um'
    )
    assert df.loc["delta56x", "cost_change"] == pytest.approx(10 / 5 - 10 / 0.005)
    assert (df.loc[["delta12x", "eps15y", "delta56x"], "change"] == "changed").all()


def test_diff_of_two_machines_lists_what_each_lacks(paper_text, write_study, cli):
    """Joint 34 renamed 37 and the linear unit in mm: six sources removed, six added,
    the others compared in the new unit; no NaN in the table or the JSON."""
    from tolalloc.study.revisions import diff

    a = write_study(paper_text, "a.toml")
    other = paper_text.replace('name = "34"', 'name = "37"').replace("34", "37")
    other = other.replace('linear = "um"', 'linear = "mm"')
    other = other.replace("delta12x = 10\n", "delta12x = 0.01\n")  # the same band, in mm
    b = write_study(other, "b.toml")
    df = diff(tolalloc.load_study(a), tolalloc.load_study(b)).set_index("name")
    gone = [f"{k}34{d}" for k in ("delta", "eps") for d in "xyz"]
    new = [n.replace("34", "37") for n in gone]
    assert (df.loc[gone, "change"] == "removed").all() and (df.loc[new, "change"] == "added").all()
    assert (df.loc[gone, "details"] == "not a source of the new machine").all()
    np.testing.assert_allclose(df.loc[gone, COSTS].to_numpy(float), [[1.0, 0.0, -1.0]] * 6)
    np.testing.assert_allclose(df.loc[new, COSTS].to_numpy(float), [[0.0, 1.0, 1.0]] * 6)
    assert df.loc["delta12x", "old_band"] == pytest.approx(0.01)  # 10 um, in mm
    assert df.loc["delta12x", "change"] == "changed"
    # the default cost, B = 10 per drawing unit, prices the same band 1000x higher in mm
    assert df.loc["delta12x", "details"] == (
        "cost reciprocal(A = 0, B = 10) per um -> reciprocal(A = 0, B = 10) per mm; unit um -> mm"
    )
    assert df.loc["eps12x", "change"] == "same" and df.loc["eps12x", "unit"] == "arcsec"
    assert not df[COSTS].isna().any(axis=None) and len(df) == 36 + 6
    shown = cli("diff", a, b)
    assert shown.exit_code == 0 and "nan" not in shown.output.lower()
    assert "6 added, 6 removed" in shown.output and "delta34x" in shown.output
    data = json.loads(cli("diff", a, b, "--json").output)  # allow_nan=False: NaN would fail
    rows = {r["name"]: r for r in data["sources"]}
    assert rows["delta34x"]["new_band"] is None and rows["delta37x"]["old_band"] is None
    assert data["counts"]["added"] == 6 and data["parent_check"] is None


def _header(name, revision, parent=None, sha=None):
    text = f'[study]\nname = "{name}"\nrevision = "{revision}"\n'
    if parent:
        text += f'parent = "{parent}"\n'
    return text, (f'[revision]\nparent_sha256 = "{sha}"\n' if sha else "")


def _study(paper_text, path, name, revision, parent=None, sha=None):
    """The paper study as revision ``revision`` named ``name``, written to ``path``."""
    head, record = _header(name, revision, parent, sha)
    body = paper_text.split("[units]", 1)[1]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(head + "\n[units]" + body + "\n" + record)
    return path


def test_children_of_one_parent_get_different_names(paper_text, tmp_path):
    from tolalloc.errors import ParameterError
    from tolalloc.study.revisions import revision_target

    b = tolalloc.load_study(_study(paper_text, tmp_path / "b.toml", "paper_revB", "B"))
    out = tmp_path / "out"
    # No sibling yet: C, in the folder (which need not exist when named with a slash).
    assert revision_target(b, f"{out}/") == (out / "paper_revC.toml", "C")
    _study(paper_text, out / "first.toml", "paper_revC", "C")
    (out / "junk.toml").write_text("not = [toml")  # not a study: takes no name
    _study(paper_text, out / "other.toml", "another_revD", "D")  # another drawing's D
    assert revision_target(b, f"{out}/") == (out / "paper_revD.toml", "D")
    assert revision_target(b, out / "mine.toml") == (out / "mine.toml", "D")
    # A file of that name blocks the name even when it is no study.
    (out / "paper_revD.toml").write_text("")
    assert revision_target(b, f"{out}/") == (out / "paper_revE.toml", "E")
    # A sibling in the parent's folder counts too.
    _study(paper_text, tmp_path / "e.toml", "paper_revE", "E")
    assert revision_target(b, f"{out}/")[1] == "F"
    with pytest.raises(ParameterError, match="never overwritten") as exc:
        revision_target(b, out / "first.toml")
    assert exc.value.parameter == "out"
    with pytest.raises(ParameterError, match="is a folder; give a file name, or"):
        revision_target(b, out)  # a folder without its slash may be a slip


def test_the_parents_hash_is_checked(paper_text, tmp_path):
    import hashlib
    import warnings

    from tolalloc.errors import StudyError
    from tolalloc.study.loader import check_parent
    from tolalloc.study.revisions import diff
    from tolalloc.study.types import StudyWarning

    a = _study(paper_text, tmp_path / "a.toml", "paper", "A")
    sha = hashlib.sha256(a.read_bytes()).hexdigest()
    b = tolalloc.load_study(
        _study(paper_text, tmp_path / "b.toml", "paper_revB", "B", "a.toml", sha)
    )
    hand = _study(paper_text, tmp_path / "h.toml", "paper_revH", "H", "a.toml")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing to say: no warning
        assert check_parent(tolalloc.load_study(a)) == ("none", None)
        assert check_parent(tolalloc.load_study(hand)) == ("unrecorded", None)
        assert check_parent(b) == ("same", None)
        assert diff(tolalloc.load_study(a), b).attrs["parent_check"] is None
    a.write_text(a.read_text().replace("delta12x = 10", "delta12x = 7"))
    with pytest.warns(StudyWarning, match="edited after revision B was made") as w:
        state, message = check_parent(b)
    assert state == "changed" and message == str(w[0].message) and sha[:12] in message
    with pytest.warns(StudyWarning, match="edited after"):
        df = diff(tolalloc.load_study(a), b)
    assert df.attrs["parent_check"] == message
    assert df.set_index("name").loc["delta12x", "change"] == "looser"  # the edit shows
    a.unlink()
    with pytest.warns(StudyWarning, match="cannot be read"):
        assert check_parent(b)[0] == "missing"
    assert check_parent(b, warn=False)[0] == "missing"
    bad = _study(paper_text, tmp_path / "x.toml", "paper_revX", "X", "a.toml", "12ab")
    with pytest.raises(StudyError, match=r"\[revision\] parent_sha256: expected 64 hex"):
        tolalloc.load_study(bad)


def test_next_revision_names():
    from tolalloc.study.revisions import next_revision

    revs = ("A", "Y", "Z", "AZ", "ZZ", "ABZ", "BAB", "9", "10", "B.2", "b")
    got = [next_revision(r) for r in revs]
    assert got == ["B", "Z", "AA", "BA", "AAA", "ACA", "BAC", "10", "11", "B.2.1", "b.1"]


def test_a_revision_elsewhere_finds_its_rail_table(paper_text, tmp_path):
    """A table path is relative to the study; the revision, written in another folder,
    points at the same file."""
    here, there = tmp_path / "a", tmp_path / "b"
    here.mkdir()
    there.mkdir()
    (here / "pitch.csv").write_text("position_mm,value\n-150,1.0\n0,2.5\n150,-1.0\n")
    text = paper_text.split("[tolerances]")[0] + "[tolerances]\n"
    text += "delta12x = 10\neps15y = 20\n"
    text += 'eps23sy = { profile = "table", table = "pitch.csv", band = 2 }\n'
    (here / "study.toml").write_text(text)
    study = tolalloc.load_study(here / "study.toml")
    result = allocate(study, 1.0, 1.0, 0.99, samples=2048, seed=1)
    rev = tolalloc.load_study(write_revision(result, there / "revB.toml"))
    assert tomllib.loads((there / "revB.toml").read_text())["tolerances"]["eps23sy"][
        "table"
    ] == str(Path("..") / "a" / "pitch.csv")
    np.testing.assert_array_equal(
        rev.tolerances["eps23sy"].table, study.tolerances["eps23sy"].table
    )
    assert rev.parent_path.resolve() == (here / "study.toml").resolve()
    assert rev.name == "line_scan_paper_revB" and rev.revision == "B"
    assert (rev.budget.x_px, rev.budget.y_px, rev.budget.yield_target) == (1.0, 1.0, 0.99)
    again = allocate(rev, 1.0, 1.0, 0.99, samples=2048, seed=1)
    rev_c = tolalloc.load_study(write_revision(again, tmp_path / "revC.toml"))
    assert (rev_c.name, rev_c.revision, rev_c.record["parent_revision"]) == (
        "line_scan_paper_revC",
        "C",
        "B",
    )
    assert rev_c.record["parent_sha256"] == rev.sha256
    np.testing.assert_array_equal(
        rev_c.tolerances["eps23sy"].table, rev.tolerances["eps23sy"].table
    )
