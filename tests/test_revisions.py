"""Revision files: a written revision reloads as the study the allocation verified
(asymmetric bands keep their centre, shifts stay where they were verified), bands
carry their step's decimals, untouched entries keep the parent's text, and the
``[revision]`` record is the one list of keys the loader accepts."""

from __future__ import annotations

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
    # The paper study's default costs: 10 / T for both kinds.
    assert df.loc["delta12x", "old_cost"] == pytest.approx(1.0)
    assert df.loc["delta12x", "new_cost"] == pytest.approx(1.25)
    assert df.loc["delta12x", "cost_change"] == pytest.approx(0.25)
    assert df.loc["eps15y", "cost_change"] == pytest.approx(10 / 25 - 10 / 20)
    assert df.loc[["delta56x"], ["new_band", "new_cost", "cost_change"]].isna().all(axis=None)
    assert df.loc[["eps56y"], ["old_band", "old_cost", "cost_change"]].isna().all(axis=None)
    attrs = diff(a, b).attrs
    assert attrs["old_cost"] == pytest.approx(1.0 + 0.5 + 2.0)
    assert attrs["new_cost"] == pytest.approx(1.25 + 0.4 + 10 / 3 + 1.0)
    assert (attrs["old_revision"], attrs["new_revision"]) == ("A", "A")
    assert attrs["old"].endswith("a.toml") and attrs["new"].endswith("b.toml")
    same = diff(a, a).set_index("name")
    assert (same.change == "same").all() and len(same) == 4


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
