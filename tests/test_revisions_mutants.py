"""Revisions and diff against hand-written expectations: the tests that a mutation
run of ``tolalloc/study/revisions.py`` (and ``loader.check_parent``) showed missing.

The revision file is checked key by key against TOML written here by hand (from a
parent written here by hand, and an allocation result whose numbers are chosen
here), not against the code's own output; the diff's texts, units and costs are
the ones a reader computes from the two drawings."""

from __future__ import annotations

import datetime as dt
import hashlib
import tomllib
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import tolalloc
from tolalloc.errors import ParameterError
from tolalloc.study.types import StudyWarning, Tolerance

PARENT = """\
# drawing LS-1, as the designer wrote it
[study]
name = "paper_revB"
revision = "B"

[budget]
x_px = 2.0
y_px = 2.0
yield = 0.99

[tolerances]
delta12x = 10          # untouched: kept as written
delta56x = 5
eps15y = { band = 20, lock = true }
eps12z = { band = [-4, 12], shift_fraction = 0.1234567890123 }
eps56y = { band = 10, profile = "table", table = "rail.csv" }
"""

SHA = "ab" * 32


def _parent(folder: Path, name="paper_revB", revision="B"):
    """A parent study as ``revision_text`` sees it: its file, names and tolerances."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "parent.toml"
    path.write_text(PARENT)
    tolerances = {
        "delta12x": Tolerance("delta12x", -10.0, 10.0),
        "delta56x": Tolerance("delta56x", -5.0, 5.0),
        "eps15y": Tolerance("eps15y", -20.0, 20.0, locked=True),
        "eps12z": Tolerance("eps12z", -4.0, 12.0, shift=0.98765432109876),
        "eps56y": Tolerance("eps56y", -10.0, 10.0, profile="table"),
    }
    return SimpleNamespace(
        path=path, name=name, revision=revision, tolerances=tolerances, sha256=SHA
    )


def _result(parent):
    return SimpleNamespace(
        parent=parent,
        tolerances={
            "delta12x": 10.0,
            "delta56x": 2.5,
            "eps15y": 20.0,
            "eps12z": 6.0,
            "eps56y": 4.0,
        },
        budget_px=(1.5, 2.5),
        yield_target=0.995,
        method="wc",
        cost=12.3456789,
        verified_yield=0.9971,
        yield_ci=(0.9965, 0.9977),
        samples=4096,
        verified_samples=3072,
        verdict_ci=(0.9958, 0.9981),
        seed=7,
        verified_seed=2**64 - 5,
        status="verified",
        surrogate_scale=1.25,
    )


def _expected(name="paper_revC", revision="C"):
    return {
        "study": {"name": name, "revision": revision, "parent": "../a/parent.toml"},
        "budget": {"x_px": 1.5, "y_px": 2.5, "yield": 0.995},
        "tolerances": {
            "delta12x": 10,
            "delta56x": 2.5,
            "eps15y": {"band": 20, "lock": True},
            # half-width 6 about the centre 4; the verified shift in drawing units, 12 decimals
            "eps12z": {"band": [-2.0, 10.0], "shift": 0.987654321099},
            "eps56y": {"band": 4.0, "profile": "table", "table": "../a/rail.csv"},
        },
        "revision": {
            "parent_revision": "B",
            "parent_sha256": SHA,
            "date": dt.date.today().isoformat(),
            "method": "wc",
            "budget_x_px": 1.5,
            "budget_y_px": 2.5,
            "yield_target": 0.995,
            "cost": 12.345679,
            "status": "verified",
            "verified_yield": 0.9971,
            "yield_ci": [0.9965, 0.9977],
            "samples": 4096,
            "verified_samples": 3072,
            "verdict_ci": [0.9958, 0.9981],
            "seed": 7,
            "verified_seed": str(2**64 - 5),
            "surrogate_scale": 1.25,
            "tolalloc_version": tolalloc.__version__,
        },
    }


RECORD_ORDER = [
    "parent_revision",
    "parent_sha256",
    "date",
    "method",
    "budget_x_px",
    "budget_y_px",
    "yield_target",
    "cost",
    "status",
    "verified_yield",
    "yield_ci",
    "samples",
    "verified_samples",
    "verdict_ci",
    "seed",
    "verified_seed",
    "surrogate_scale",
    "tolalloc_version",
]


def test_the_revision_text_is_the_hand_written_file(tmp_path):
    from tolalloc.study.revisions import revision_text

    result = _result(_parent(tmp_path / "a"))
    text = revision_text(result, tmp_path / "b" / "new.toml")
    assert tomllib.loads(text) == _expected()
    assert list(tomllib.loads(text)["revision"]) == RECORD_ORDER
    # The parent's text stands where nothing changed, comments included.
    assert "delta12x = 10          # untouched: kept as written\n" in text
    assert "# drawing LS-1, as the designer wrote it\n" in text
    assert "eps15y = { band = 20, lock = true }\n" in text
    assert "# written by tolalloc allocate: how this revision was obtained\n" in text
    assert "shift_fraction" not in text
    named = revision_text(result, tmp_path / "b" / "new.toml", "E")
    assert tomllib.loads(named) == _expected("paper_revE", "E")


def test_write_revision_writes_the_next_free_name_and_never_overwrites(tmp_path):
    from tolalloc.study.revisions import write_revision

    result = _result(_parent(tmp_path / "a"))
    out = tmp_path / "b"
    first = write_revision(result, f"{out}/")
    assert first == out / "paper_revC.toml"
    assert tomllib.loads(first.read_text()) == _expected()
    second = write_revision(result, f"{out}/")  # a sibling C exists now
    assert second == out / "paper_revD.toml"
    assert tomllib.loads(second.read_text()) == _expected("paper_revD", "D")
    before = first.read_text()
    with pytest.raises(ParameterError, match="never overwritten") as exc:
        write_revision(result, first)
    assert exc.value.parameter == "out" and first.read_text() == before


def test_a_file_written_meanwhile_is_never_overwritten(tmp_path, monkeypatch):
    """Another run may write the chosen name between the choice and the write."""
    from tolalloc.errors import TolallocError
    from tolalloc.study import revisions

    parent = _parent(tmp_path / "a")
    out = tmp_path / "b" / "new.toml"
    out.parent.mkdir()
    read = []

    def meanwhile(base, folders):
        read.append(base)
        out.write_text("another run's")
        return set()

    monkeypatch.setattr(revisions, "_revisions_of", meanwhile)
    with pytest.raises(ParameterError, match="never overwritten") as exc:
        revisions.revision_target(parent, out)
    assert exc.value.parameter == "out" and read == ["paper"]
    read.clear()  # an existing file is refused at once, before any sibling is read
    with pytest.raises(ParameterError, match="never overwritten"):
        revisions.revision_target(parent, out)
    assert read == []
    monkeypatch.setattr(revisions, "revision_target", lambda parent, out: (out, "C"))
    with pytest.raises(TolallocError, match="never overwritten"):
        revisions.write_revision(_result(parent), out)
    assert out.read_text() == "another run's"


def _sibling(path: Path, name, revision=None):
    path.parent.mkdir(parents=True, exist_ok=True)
    text = f'[study]\nname = "{name}"\n'
    path.write_text(text + (f'revision = "{revision}"\n' if revision else ""))


def test_a_file_that_is_no_study_does_not_stop_the_search(tmp_path):
    from tolalloc.study.revisions import revision_target

    parent = _parent(tmp_path / "a")
    out = tmp_path / "out"
    (out).mkdir()
    (out / "0junk.toml").write_text("not = [toml")  # sorts first
    (out / "1latin1.toml").write_bytes('[study]\nname = "caf\xe9"\n'.encode("latin-1"))
    _sibling(out / "2first.toml", "paper_revC", "C")
    assert revision_target(parent, f"{out}/") == (out / "paper_revD.toml", "D")


def test_the_errors_of_revision_target_name_out(tmp_path):
    from tolalloc.study.revisions import revision_target

    parent = _parent(tmp_path / "a")
    folder = tmp_path / "a"
    with pytest.raises(ParameterError) as exc:
        revision_target(parent, folder)
    assert exc.value.parameter == "out"
    assert exc.value.detail == (
        f"'{folder}' is a folder; give a file name, or '{folder}/' to write "
        "<name>_rev<R>.toml in it"
    )
    # A folder whose name the file system refuses: said, with the name given.
    long = tmp_path / ("x" * 300)
    with pytest.raises(ParameterError) as exc:
        revision_target(parent, f"{long}/")
    assert exc.value.parameter == "out"
    assert exc.value.detail == f"cannot use '{long}': File name too long"
    # A file name too long is not taken for a folder.
    with pytest.raises(ParameterError) as exc:
        revision_target(parent, tmp_path / ("y" * 300 + ".toml"))
    assert exc.value.parameter == "out" and "is a folder" not in str(exc.value)
    # A name the file system takes but the temporary file's would not.
    with pytest.raises(ParameterError, match="file name is 250 bytes") as exc:
        revision_target(_parent(tmp_path / "c", "p" * 240), f"{tmp_path / 'd'}/")
    assert exc.value.parameter == "out"


def test_next_revision_carries_over_every_z():
    from tolalloc.study.revisions import next_revision

    assert [next_revision(r) for r in ("AZZ", "AZZZ", "BZZY", "ZZZ")] == [
        "BAA",
        "BAAA",
        "BZZZ",
        "AAAA",
    ]


COLUMNS = ["name", "unit", "old_band", "new_band", "change", "details"]
COLUMNS += ["old_cost", "new_cost", "cost_change"]


def test_a_diff_with_nothing_to_list_still_has_its_columns(with_tolerances):
    from tolalloc.study.revisions import diff

    a = with_tolerances("", "a.toml")
    b = with_tolerances("", "b.toml")
    df = diff(a, b)
    assert list(df.columns) == COLUMNS and len(df) == 0
    assert df.attrs["counts"] == {} and df.attrs["old_cost"] == df.attrs["new_cost"] == 0
    one = diff(a, with_tolerances("delta12x = 10\n", "c.toml"))
    assert list(one.columns) == COLUMNS and one.new_band.tolist() == [10.0]


def test_the_parent_is_checked_only_when_asked_and_only_against_its_own_file(
    with_tolerances, paper_text, tmp_path
):
    from tolalloc.study.revisions import diff

    c_path = tmp_path / "c.toml"
    c_path.write_text(paper_text)
    sha = hashlib.sha256(c_path.read_bytes()).hexdigest()
    head = '[study]\nname = "paper_revB"\nrevision = "B"\nparent = "c.toml"\n'
    body = paper_text.split("[units]", 1)[1]
    (tmp_path / "b.toml").write_text(
        f'{head}\n[units]{body}\n[revision]\nparent_sha256 = "{sha}"\n'
    )
    b = tolalloc.load_study(tmp_path / "b.toml")
    a = with_tolerances("delta12x = 10\n", "a.toml")
    c_path.write_text(paper_text.replace("delta12x = 10", "delta12x = 7"))  # edited
    c = tolalloc.load_study(c_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert diff(a, b).attrs["parent_check"] is None  # b's parent is c, not a
        assert diff(c, b, check=False).attrs["parent_check"] is None
    with pytest.warns(StudyWarning, match="edited after"):
        assert diff(c, b).attrs["parent_check"] is not None


def test_the_diff_of_two_machines_in_other_units(paper_text, write_study):
    """Joint 34 renamed 37, linear unit mm in the new drawing: a removed source keeps the
    old drawing's unit and band, an added one says it is new, and bounds and centres
    are compared in the new unit (2 um = 0.002 mm)."""
    from tolalloc.study.revisions import diff

    old = paper_text.split("[tolerances]")[0] + "[tolerances]\n"
    old += "delta12x = { band = 10, min = 2 }\ndelta56x = { band = [-5, 8] }\n"
    old += "delta34x = 10\neps34y = 20\n"
    new = old.replace('name = "34"', 'name = "37"').replace("34", "37")
    new = new.replace('linear = "um"', 'linear = "mm"')
    new = new.replace("{ band = 10, min = 2 }", "{ band = 0.01, min = 0.001 }")
    new = new.replace("{ band = [-5, 8] }", "{ band = [-0.005, 0.008] }")
    new = new.replace("delta37x = 10", "delta37x = 0.004")
    assert 'linear = "mm"' in new and "delta37x = 0.004" in new
    a = tolalloc.load_study(write_study(old, "a.toml"))
    b = tolalloc.load_study(write_study(new, "b.toml"))
    df = diff(a, b).set_index("name")
    assert df.loc["delta34x", ["unit", "old_band", "new_band", "change"]].tolist() == [
        "um",
        10.0,
        None,
        "removed",
    ]
    assert df.loc["eps34y", "unit"] == "arcsec"
    assert df.loc["delta37x", ["unit", "old_band", "new_band", "change"]].tolist() == [
        "mm",
        None,
        0.004,
        "added",
    ]
    assert df.loc["delta37x", "details"] == "not a source of the old machine"
    assert df.loc["delta34x", "details"] == "not a source of the new machine"
    per = "cost reciprocal(A = 0, B = 10) per um -> reciprocal(A = 0, B = 10) per mm"
    assert df.loc["delta12x", "details"] == f"min 0.002 -> 0.001; {per}; unit um -> mm"
    assert df.loc["delta56x", "details"] == f"{per}; unit um -> mm"
    assert df.loc["delta56x", "old_band"] == pytest.approx(0.0065)


def test_the_diff_writes_every_cost_model(with_tolerances):
    from tolalloc.study.revisions import diff

    a = with_tolerances(
        'delta15x = { band = 10, cost = { model = "sutherland", B = 2, k = 1.5 } }\n'
        'delta12x = { band = 10, cost = { model = "reciprocal", B = 5, weight = 0.5 } }\n',
        "a.toml",
    )
    b = with_tolerances(
        'delta15x = { band = 10, cost = { model = "exponential", B = 3, m = 0.2, weight = 2 } }\n'
        'delta12x = { band = 10, cost = { model = "reciprocal", B = 5, weight = 1 } }\n',
        "b.toml",
    )
    df = diff(a, b).set_index("name")
    assert df.loc["delta15x", "details"] == (
        "cost sutherland(A = 0, B = 2, k = 1.5) -> exponential(A = 0, B = 3, m = 0.2, weight = 2)"
    )
    assert df.loc["delta12x", "details"] == (
        "cost reciprocal(A = 0, B = 5, weight = 0.5) -> reciprocal(A = 0, B = 5)"
    )
    # 2 T^-1.5 and 2 (3 exp(-0.2 T)) at T = 10; 0.5 (5 / 10) and 5 / 10
    old, new = 2 * 10**-1.5, 2 * 3 * np.exp(-2.0)
    assert df.loc["delta15x", ["old_cost", "new_cost", "cost_change"]].tolist() == pytest.approx(
        [old, new, new - old]
    )
    assert df.loc["delta12x", ["old_cost", "new_cost"]].tolist() == pytest.approx([0.25, 0.5])


def test_equal_and_same_within_1e_12_relative_and_absolute_below_one():
    """The documented tolerance, at its edges: 1e-12 relative, absolute under 1."""
    from tolalloc.study.revisions import _change, _equal

    assert _equal(1e-12, 0.0) and _equal(1e-13, 0.0) and not _equal(1.5e-12, 0.0)
    assert _equal(1e6, 1e6 + 1e-7) and _equal(1e6 + 1e-7, 1e6) and not _equal(1e6, 1e6 + 1e-5)
    assert _equal(1, 1) and not _equal(1, 2) and _equal("a", "a") and not _equal(None, 0.0)
    assert _change(1e-12, 2e-12) == "same"  # exactly 1e-12 apart
    assert _change(0.5, 0.5 + 1.5e-12) == "looser" and _change(0.5, 0.5 - 1.5e-12) == "tighter"
    assert _change(1e6, 1e6 + 1e-7) == "same" and _change(1e6, 1e6 + 1e-5) == "looser"
    assert _change(None, None) == "same"
    assert (_change(None, 1.0), _change(1.0, None)) == ("added", "removed")


def test_the_diff_text_of_values():
    from tolalloc.study.revisions import _text

    assert [_text(v) for v in (None, True, False, 1.5, 2, 1e-7, "table")] == [
        "none",
        "true",
        "false",
        "1.5",
        "2",
        "1e-07",
        "table",
    ]


def test_a_path_that_cannot_be_resolved_is_not_the_same_file(monkeypatch, tmp_path):
    from tolalloc.study.revisions import _same_file

    p = tmp_path / "a.toml"
    p.write_text("")
    assert _same_file(p, tmp_path / "." / "a.toml") and not _same_file(p, tmp_path / "b")

    def refuse(self, strict=False):
        raise OSError(40, "Too many levels of symbolic links")

    monkeypatch.setattr(Path, "resolve", refuse)
    assert _same_file(p, p) is False


def _where(warning):
    """The file a warning is attributed to; under mutmut, whose trampoline adds two
    frames between a test and the function, the caller's file cannot be seen."""
    return __file__ if "mutmut" in warning.filename else warning.filename


def test_check_parent_says_what_changed_in_full(paper_text, tmp_path):
    from tolalloc.study.loader import check_parent

    a = tmp_path / "a.toml"
    a.write_text(paper_text)
    sha = hashlib.sha256(a.read_bytes()).hexdigest()
    head = '[study]\nname = "paper_revB"\nrevision = "B"\nparent = "a.toml"\n'
    body = paper_text.split("[units]", 1)[1]
    (tmp_path / "b.toml").write_text(
        f'{head}\n[units]{body}\n[revision]\nparent_sha256 = "{sha}"\n'
    )
    b = tolalloc.load_study(tmp_path / "b.toml")
    edited = paper_text.replace("delta12x = 10", "delta12x = 7")
    a.write_text(edited)
    now = hashlib.sha256(edited.encode()).hexdigest()
    expected = (
        f"{tmp_path / 'b.toml'}: parent 'a.toml' was edited after revision B was made "
        f"from it (SHA-256 {now[:12]}... now, {sha[:12]}... recorded): differences from "
        "it include those edits, not only this revision's"
    )
    with pytest.warns(StudyWarning) as w:
        assert check_parent(b) == ("changed", expected)
    assert str(w[0].message) == expected
    assert _where(w[0]) == __file__  # said where it was asked, not inside the loader
    a.unlink()
    missing = (
        f"{tmp_path / 'b.toml'}: parent 'a.toml' cannot be read (No such file or "
        "directory): revision B cannot be compared with it"
    )
    with pytest.warns(StudyWarning) as w:
        assert check_parent(b) == ("missing", missing)
    assert _where(w[0]) == __file__
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_parent(b, warn=False) == ("missing", missing)


def test_only_the_study_s_own_revision_is_a_name_suffix(tmp_path):
    """``scanner_review`` (revision A) once counted as revision "iew" of ``scanner``: its
    next revision was named ``scanner_revC`` and took a letter of the other study's."""
    from tolalloc.study.revisions import base_name, revision_target

    assert base_name("paper_revC", "C") == "paper"
    assert base_name("scanner_review", "A") == "scanner_review"
    assert base_name("scanner_rev_x", "A") == "scanner_rev_x"
    assert base_name("_revB", "B") == "_revB"  # never an empty base
    out = tmp_path / "out"
    out.mkdir()
    (out / "scanner_revB.toml").write_text('[study]\nname = "scanner_revB"\nrevision = "B"\n')
    parent = _parent(tmp_path / "a", name="scanner_review", revision="A")
    path, rev = revision_target(parent, f"{out}/")
    assert (path.name, rev) == ("scanner_review_revB.toml", "B")
    other = _parent(tmp_path / "b", name="scanner", revision="A")
    path, rev = revision_target(other, f"{out}/")
    assert (path.name, rev) == ("scanner_revC.toml", "C")  # B is taken by scanner's own
