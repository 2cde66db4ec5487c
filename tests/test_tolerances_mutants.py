"""Edges of the ``[tolerances]`` parser the broad tests leave open (found by mutation
testing of tolalloc/study/tolerances.py): band limits and their boundaries, the key
each refusal names, defaults and the joint notes a source inherits, the allocation
keys, the rail profiles and the unknown-source message. Every expectation is written
out by hand from the entry (never read back from the parser)."""

from __future__ import annotations

import warnings
from types import SimpleNamespace

import numpy as np
import pytest

from tolalloc.study.reader import Reader
from tolalloc.study.tolerances import parse_tolerances, unknown_source
from tolalloc.study.types import StudyWarning

SOURCES = ["delta12x", "eps12y", "eps15y", "delta23sx", "eps23sy", "delta56x"]
JOINTS = {"12": {"description": "rail seat", "drawing": "LS-1001"}, "23s": {}, "15": {}}


def rail(travel=(-10.0, 10.0)):
    return SimpleNamespace(sources=("delta23sx", "eps23sy"), travel_mm=travel)


def parse(entries, tmp_path=None, doc=None, joints=None, rail_=None):
    doc = dict(doc or {})
    doc["tolerances"] = entries
    path = (tmp_path / "study.toml") if tmp_path is not None else "study.toml"
    return parse_tolerances(Reader(path), doc, SOURCES, rail_, joints)


def refusal(entries, **kw) -> str:
    with pytest.raises(ValueError) as info:
        parse(entries, **kw)
    return str(info.value)


# -- bands -------------------------------------------------------------------------


def test_a_number_is_a_symmetric_band_with_the_default_distribution():
    t = parse({"delta12x": 4})["delta12x"]
    assert (t.lower, t.upper, t.distribution, t.coverage, t.shift) == (-4.0, 4.0, "normal", 3.0, 0)
    assert t.name == "delta12x" and t.value is None and t.profile == "constant" and not t.locked
    assert (t.min_band, t.max_band, t.cost) == (None, None, None)
    tiny = parse({"delta12x": 1e-9})["delta12x"]  # any band above zero is a band
    assert (tiny.lower, tiny.upper) == (-1e-9, 1e-9)


def test_an_asymmetric_band_keeps_its_limits():
    t = parse({"delta12x": {"band": [-5, 8]}})["delta12x"]
    assert (t.lower, t.upper) == (-5.0, 8.0) and t.centre == 1.5
    near = parse({"delta12x": {"band": [2.0, 2.5]}})["delta12x"]
    assert (near.lower, near.upper) == (2.0, 2.5)


@pytest.mark.parametrize(
    "band, message",
    [
        (0, "[tolerances] delta12x.band: expected a band greater than zero, got 0.0"),
        (-2, "[tolerances] delta12x.band: expected a band greater than zero, got -2.0"),
        ([3, 3], "[tolerances] delta12x.band: expected lower < upper, got [3.0, 3.0]"),
        ([4, 3], "[tolerances] delta12x.band: expected lower < upper, got [4.0, 3.0]"),
        (
            [1, 2, 3],
            "[tolerances] delta12x.band: expected a number t (for +-t) or [lower, upper], "
            "got a list of 3",
        ),
        ([1], "got a list of 1"),
        ([1, "x"], "[tolerances] delta12x.band[1]: expected a number, got the string 'x'"),
        (["x", 1], "[tolerances] delta12x.band[0]: expected a number"),
        ("x", "[tolerances] delta12x.band: expected a number, got the string 'x'"),
    ],
)
def test_a_bad_band_is_refused_at_its_key(band, message):
    text = refusal({"delta12x": {"band": band}})
    assert text.startswith("study.toml: ") and message in text, text


def test_a_missing_band_names_the_band_key():
    text = refusal({"delta12x": {"distribution": "uniform"}})
    assert (
        text
        == "study.toml: [tolerances] delta12x.band: missing required key (or give a fixed 'value')"
    )


def test_a_fixed_value_is_a_point_and_takes_nothing_else():
    t = parse({"delta12x": {"value": 3}})["delta12x"]
    assert (t.name, t.lower, t.upper, t.value, t.random) == ("delta12x", 3.0, 3.0, 3.0, False)
    text = refusal({"delta12x": {"value": "3"}})
    assert "[tolerances] delta12x value: expected a number, got the string '3'" in text
    text = refusal({"delta12x": {"value": 3, "shift": 1}})
    assert "[tolerances] delta12x: a fixed 'value' takes no band, distribution, shift" in text
    # a note is not a band key: a fixed value may carry one
    noted = parse({"delta12x": {"value": 3, "note": "measured"}})["delta12x"]
    assert noted.value == 3.0 and noted.note == "measured"


def test_an_unknown_key_lists_every_key_of_a_constant_entry():
    text = refusal({"delta12x": {"band": 1, "shfit": 1}})
    expected = [
        "band", "cost", "coverage", "description", "distribution", "drawing", "lock", "max",
        "min", "note", "profile", "shift", "shift_fraction", "value",
    ]  # fmt: skip
    assert "[tolerances] delta12x: unknown key 'shfit' (did you mean 'shift'?)" in text
    assert f"expected one of {expected}" in text


def test_an_explicit_constant_profile_is_a_plain_band():
    t = parse({"delta12x": {"band": 2, "profile": "constant"}})["delta12x"]
    assert (t.lower, t.upper, t.profile) == (-2.0, 2.0, "constant")


# -- distribution, coverage, shift -------------------------------------------------


def test_defaults_fill_distribution_and_coverage():
    doc = {"defaults": {"distribution": "uniform", "coverage": 2.5}}
    t = parse({"delta12x": 1, "eps15y": {"band": 1, "coverage": 4}}, doc=doc)
    assert (t["delta12x"].distribution, t["delta12x"].coverage) == ("uniform", 2.5)
    assert (t["eps15y"].distribution, t["eps15y"].coverage) == ("uniform", 4.0)
    own = parse({"delta12x": {"band": 1, "distribution": "triangular"}})["delta12x"]
    assert own.distribution == "triangular"


@pytest.mark.parametrize(
    "defaults, message",
    [
        ({"coverage": 0}, "study.toml: [defaults] coverage: expected a positive number, got 0"),
        ({"distribution": "gauss"}, "study.toml: [defaults] distribution: expected one of"),
        ({"distrib": "normal"}, "study.toml: [defaults]: unknown key 'distrib'"),
        ({"coverage": "3"}, "study.toml: [defaults] coverage: expected a number"),
    ],
)
def test_bad_defaults_are_refused(defaults, message):
    assert message in refusal({"delta12x": 1}, doc={"defaults": defaults})


def test_a_bad_distribution_or_coverage_names_its_key():
    text = refusal({"delta12x": {"band": 1, "distribution": "gauss"}})
    assert "[tolerances] delta12x distribution: expected one of" in text
    text = refusal({"delta12x": {"band": 1, "coverage": -1}})
    assert "[tolerances] delta12x coverage: expected a positive number, got -1" in text


def test_shift_and_shift_fraction():
    t = parse({"delta12x": {"band": [-5, 8], "shift": -2}})["delta12x"]
    assert t.shift == -2.0 and t.process_mean == -0.5
    # shift_fraction is a fraction of the half-band: 0.5 * 6.5 = 3.25
    f = parse({"delta12x": {"band": [-5, 8], "shift_fraction": 0.5}})["delta12x"]
    assert f.shift == 3.25 and f.process_mean == 4.75
    text = refusal({"delta12x": {"band": 4, "shift": 1, "shift_fraction": 0.1}})
    assert "[tolerances] delta12x: give 'shift' or 'shift_fraction', not both" in text
    text = refusal({"delta12x": {"band": 4, "shift_fraction": "0.1"}})
    assert "[tolerances] delta12x shift_fraction: expected a number, got the string" in text


@pytest.mark.parametrize("shift", [10, -10, 12])
def test_a_shift_to_or_past_the_band_s_limits_is_refused(shift):
    text = refusal({"delta12x": {"band": 10, "shift": shift}})
    assert text == (
        f"study.toml: [tolerances] delta12x.shift: mean shift puts the process mean at "
        f"{shift}, outside [-10, 10]"
    )


def test_a_shift_just_inside_the_band_loads():
    for shift in (9.99, -9.99):
        assert parse({"delta12x": {"band": 10, "shift": shift}})["delta12x"].shift == shift
    # asymmetric: centre 1.5, upper 8: a shift of 6.4 keeps the mean (7.9) inside
    assert parse({"delta12x": {"band": [-5, 8], "shift": 6.4}})["delta12x"].shift == 6.4
    text = refusal({"delta12x": {"band": [-5, 8], "shift": 6.5}})
    assert "process mean at 8, outside [-5, 8]" in text


# -- notes -------------------------------------------------------------------------


def test_a_source_takes_its_joint_s_notes_for_the_keys_it_does_not_set():
    t = parse({"delta12x": {"band": 1, "drawing": "LS-7"}, "eps12y": 1, "eps15y": 1}, joints=JOINTS)
    assert t["delta12x"].notes == {"description": "rail seat", "drawing": "LS-7"}
    assert t["eps12y"].notes == {"description": "rail seat", "drawing": "LS-1001"}
    assert t["eps15y"].notes == {}
    assert parse({"delta12x": 1})["delta12x"].notes == {}  # no joints given


def test_a_note_that_is_no_string_is_refused_at_its_key():
    text = refusal({"delta12x": {"band": 1, "drawing": 7}})
    assert "[tolerances] delta12x drawing: expected a string, got 7" in text


# -- allocation keys ---------------------------------------------------------------


def test_lock_min_max_are_read():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a band within its bounds loads without a word
        t = parse({"delta12x": {"band": 5, "lock": True, "min": 1, "max": 9}})["delta12x"]
    assert (t.locked, t.min_band, t.max_band, t.cost) == (True, 1.0, 9.0, None)
    only_min = parse({"delta12x": {"band": 5, "min": 1}})["delta12x"]
    assert (only_min.locked, only_min.min_band, only_min.max_band) == (False, 1.0, None)
    only_max = parse({"delta12x": {"band": 5, "max": 9}})["delta12x"]
    assert (only_max.min_band, only_max.max_band) == (None, 9.0)
    unlocked = parse({"delta12x": {"band": 5, "lock": False}})["delta12x"]
    assert unlocked.locked is False and (unlocked.lower, unlocked.upper) == (-5.0, 5.0)


@pytest.mark.parametrize(
    "extra, message",
    [
        ({"lock": 1}, "[tolerances] delta12x.lock: expected true or false, got 1"),
        ({"lock": "yes"}, "[tolerances] delta12x.lock: expected true or false, got 'yes'"),
        ({"min": 5, "max": 5}, "[tolerances] delta12x.min: expected min < max, got 5.0 and 5.0"),
        ({"min": 6, "max": 5}, "[tolerances] delta12x.min: expected min < max, got 6.0 and 5.0"),
        ({"min": 0}, "[tolerances] delta12x min: expected a positive number, got 0"),
        ({"max": -1}, "[tolerances] delta12x max: expected a positive number, got -1"),
    ],
)
def test_bad_allocation_keys_are_refused_at_their_key(extra, message):
    assert message in refusal({"delta12x": {"band": 5, **extra}})


def test_allocation_keys_need_a_band_and_the_message_names_the_first():
    # sorted: 'lock' < 'max' < 'min'
    text = refusal({"delta12x": {"value": 3, "min": 1, "max": 5, "lock": True}})
    assert text == "study.toml: [tolerances] delta12x: 'lock' needs a band to allocate"
    text = refusal({"delta12x": {"value": 3, "min": 1, "max": 5}})
    assert text.endswith(": 'max' needs a band to allocate")


def test_a_band_outside_its_bounds_loads_with_a_warning_naming_file_and_key():
    with pytest.warns(StudyWarning) as record:
        t = parse({"delta12x": {"band": 10, "max": 8}})["delta12x"]
    assert t.max_band == 8.0 and (t.lower, t.upper) == (-10.0, 10.0)
    assert [str(w.message) for w in record] == [
        "study.toml: [tolerances] delta12x: half-band 10 is above its own max = 8; "
        "the allocation proposes only bands within the bounds"
    ]


def test_a_source_s_cost_falls_back_to_its_kind_s_default():
    doc = {"costs": {"linear": {"model": "spotts", "B": 7}, "angular": {"B": 11, "k": 2}}}
    t = parse(
        {"delta12x": {"band": 1, "cost": {"A": 1}}, "eps15y": {"band": 1, "cost": {"A": 2}}},
        doc=doc,
    )
    lin, ang = t["delta12x"].cost, t["eps15y"].cost
    assert (lin.model, lin.A, lin.B) == ("spotts", 1.0, 7.0)
    assert (ang.A, ang.B, ang.k) == (2.0, 11.0, 2.0)
    text = refusal({"delta12x": {"band": 1, "cost": 3}})
    assert text.startswith("study.toml: [tolerances] delta12x.cost: expected a table")


def test_bad_cost_defaults_are_refused():
    assert "study.toml: [costs]: unknown key 'radial'" in refusal(
        {"delta12x": 1}, doc={"costs": {"radial": {}}}
    )
    assert "study.toml: [costs.angular] B: expected a positive number" in refusal(
        {"delta12x": 1}, doc={"costs": {"angular": {"B": 0}}}
    )


# -- rail profiles -----------------------------------------------------------------


def test_only_rail_sources_take_a_profile():
    entry = {"band": 2, "profile": "periodic", "period_mm": 5}
    message = "only the guide rail's sources (the prismatic joint) take a profile"
    assert f"[tolerances] delta12x.profile: {message}" in refusal({"delta12x": entry})
    # a rail exists, but delta12x is not its source
    assert f"[tolerances] delta12x.profile: {message}" in refusal({"delta12x": entry}, rail_=rail())
    assert f"[tolerances] delta23sx.profile: {message}" in refusal({"delta23sx": entry})
    text = refusal({"delta23sx": {"band": 2, "profile": "wavy"}}, rail_=rail())
    assert "[tolerances] delta23sx profile: expected one of" in text


def test_polynomial_and_periodic_profiles():
    t = parse(
        {
            "delta23sx": {"band": [-1, 3], "profile": "polynomial"},
            "eps23sy": {"band": 2, "profile": "periodic", "period_mm": 5},
        },
        rail_=rail(),
    )
    p, q = t["delta23sx"], t["eps23sy"]
    assert (p.name, q.name) == ("delta23sx", "eps23sy")
    assert (p.lower, p.upper, p.distribution, p.profile, p.degree) == (
        -1.0, 3.0, "uniform", "polynomial", 3,
    )  # fmt: skip
    assert (q.lower, q.upper, q.distribution, q.profile, q.period_mm) == (
        -2.0, 2.0, "uniform", "periodic", 5.0,
    )  # fmt: skip
    one = parse({"delta23sx": {"band": 1, "profile": "polynomial", "degree": 1}}, rail_=rail())
    top = parse({"delta23sx": {"band": 1, "profile": "polynomial", "degree": 12}}, rail_=rail())
    assert one["delta23sx"].degree == 1 and top["delta23sx"].degree == 12


@pytest.mark.parametrize(
    "entry, message",
    [
        (
            {"profile": "polynomial"},
            "[tolerances] delta23sx.band: missing required key: a polynomial profile needs a band",
        ),
        (
            {"profile": "periodic", "period_mm": 5},
            "[tolerances] delta23sx.band: missing required key: a periodic profile needs a band",
        ),
        (
            {"band": 1, "profile": "polynomial", "degree": 13},
            "[tolerances] delta23sx degree: expected a low order (1 to 12), got 13",
        ),
        (
            {"band": 1, "profile": "polynomial", "degree": 0},
            "[tolerances] delta23sx degree: expected an integer >= 1, got 0",
        ),
        (
            {"band": 1, "profile": "periodic"},
            "[tolerances] delta23sx period_mm: missing required key",
        ),
        (
            {"band": 1, "profile": "periodic", "period_mm": 0},
            "[tolerances] delta23sx period_mm: expected a positive number",
        ),
        (
            {"band": 0, "profile": "periodic", "period_mm": 5},
            "[tolerances] delta23sx.band: expected a band greater than zero",
        ),
    ],
)
def test_bad_profiles_are_refused_at_their_key(entry, message):
    assert message in refusal({"delta23sx": entry}, rail_=rail())


@pytest.mark.parametrize(
    "kind, extra, expected",
    [
        (
            "polynomial",
            {"degree": 2, "distribution": "uniform"},
            "['band', 'cost', 'degree', 'description', 'drawing', 'lock', 'max', 'min', "
            "'note', 'profile']",
        ),
        (
            "periodic",
            {"period_mm": 2, "shift": 1},
            "['band', 'cost', 'description', 'drawing', 'lock', 'max', 'min', 'note', "
            "'period_mm', 'profile']",
        ),
    ],
)
def test_an_unknown_profile_key_lists_the_profile_s_keys(kind, extra, expected):
    text = refusal({"delta23sx": {"band": 1, "profile": kind, **extra}}, rail_=rail())
    assert "[tolerances] delta23sx: unknown key" in text and f"expected one of {expected}" in text


def write_table(tmp_path, text="position_mm,value\n-10,1.5\n0,2\n10,-1\n"):
    (tmp_path / "pitch.csv").write_text(text)


def test_a_table_profile_reads_its_csv_next_to_the_study(tmp_path):
    write_table(tmp_path)
    doc = {"defaults": {"distribution": "triangular", "coverage": 2}}
    t = parse(
        {
            "delta23sx": {"profile": "table", "table": "pitch.csv"},
            "eps23sy": {"profile": "table", "table": "pitch.csv", "band": [-1, 2]},
        },
        tmp_path=tmp_path,
        doc=doc,
        rail_=rail(),
    )
    bare, banded = t["delta23sx"], t["eps23sy"]
    rows = [[-10.0, 1.5], [0.0, 2.0], [10.0, -1.0]]
    assert bare.profile == "table" and np.array_equal(bare.table, rows)
    assert (bare.lower, bare.upper, bare.random) == (0.0, 0.0, False)
    assert banded.profile == "table" and np.array_equal(banded.table, rows)
    assert (banded.lower, banded.upper) == (-1.0, 2.0)
    assert (banded.distribution, banded.coverage) == ("triangular", 2.0)  # the defaults
    own = parse(
        {
            "delta23sx": {
                "profile": "table", "table": "pitch.csv", "band": 1,
                "distribution": "truncnormal", "coverage": 4,
            }
        },
        tmp_path=tmp_path,
        rail_=rail(),
    )["delta23sx"]  # fmt: skip
    assert (own.distribution, own.coverage, own.lower, own.upper) == ("truncnormal", 4.0, -1, 1)


def test_a_table_without_a_band_cannot_be_allocated(tmp_path):
    write_table(tmp_path)
    entry = {"profile": "table", "table": "pitch.csv", "lock": True}
    text = refusal({"delta23sx": entry}, tmp_path=tmp_path, rail_=rail())
    assert text.endswith("[tolerances] delta23sx: 'lock' needs a band to allocate")
    locked = parse({"delta23sx": {**entry, "band": 1, "max": 4}}, tmp_path=tmp_path, rail_=rail())[
        "delta23sx"
    ]
    assert (locked.locked, locked.max_band, locked.profile) == (True, 4.0, "table")


def test_an_unknown_table_key_lists_the_table_s_keys(tmp_path):
    write_table(tmp_path)
    entry = {"profile": "table", "table": "pitch.csv", "degree": 2}
    text = refusal({"delta23sx": entry}, tmp_path=tmp_path, rail_=rail())
    expected = [
        "band", "cost", "coverage", "description", "distribution", "drawing", "lock", "max",
        "min", "note", "profile", "table",
    ]  # fmt: skip
    assert "[tolerances] delta23sx: unknown key 'degree'" in text
    assert f"expected one of {expected}" in text


def test_a_bad_table_names_the_key_the_file_and_the_column(tmp_path):
    csv = tmp_path / "pitch.csv"
    entry = {"delta23sx": {"profile": "table", "table": "pitch.csv"}}
    write_table(tmp_path, "position_mm,value\n-10,1\n0,x\n10,2\n")
    text = refusal(entry, tmp_path=tmp_path, rail_=rail())
    assert text == (
        f"{tmp_path / 'study.toml'}: [tolerances] delta23sx.table ({csv}): "
        "column value: row 2: expected a finite number, got 'x'"
    )
    write_table(tmp_path, "position_mm,value\n-5,1\n10,2\n")  # misses -10 .. -5
    text = refusal(entry, tmp_path=tmp_path, rail_=rail())
    assert text == (
        f"{tmp_path / 'study.toml'}: [tolerances] delta23sx.table ({csv}): covers -5 to 10 mm "
        "but the rail travels -10 to 10 mm; the table must cover the whole travel"
    )
    text = refusal({"delta23sx": {"profile": "table"}}, tmp_path=tmp_path, rail_=rail())
    assert "[tolerances] delta23sx table: missing required key" in text


# -- the table and unknown sources -------------------------------------------------


def test_a_missing_tolerances_table_is_refused():
    with pytest.raises(ValueError, match=r"^study\.toml: \[tolerances\]: missing required table"):
        parse_tolerances(Reader("study.toml"), {}, SOURCES)
    assert "[tolerances]: expected a table, got 3" in refusal(3)


def test_an_unknown_source_names_the_chain_s_joints_or_its_sources():
    text = refusal({"delta12X": 1}, joints=JOINTS)
    assert text == (
        "study.toml: [tolerances] delta12X: unknown source 'delta12X' (did you mean "
        "'delta12x'?); a source is delta or eps, a joint's name and x, y or z, and the "
        "chain's joints are 12, 23s, 15"
    )
    text = refusal({"camera": 1})
    assert text == (
        "study.toml: [tolerances] camera: unknown source 'camera'; the chain's sources are "
        "delta12x, eps12y, eps15y, delta23sx, eps23sy, delta56x"
    )


def test_unknown_source_shows_at_most_six_sources():
    seven = [f"delta{j}x" for j in (12, 23, 34, 45, 56, 67, 78)]
    assert unknown_source("zz", seven) == (
        "unknown source 'zz'; the chain's sources are delta12x, delta23x, delta34x, delta45x, "
        "delta56x, delta67x, ... (7 in all)"
    )
    assert unknown_source("zz", seven[:6], ()) == (
        "unknown source 'zz'; the chain's sources are delta12x, delta23x, delta34x, delta45x, "
        "delta56x, delta67x"
    )
    assert unknown_source("delta12y", seven, iter(["12", "23"])).endswith(
        "(did you mean 'delta12x'?); a source is delta or eps, a joint's name and x, y or z, "
        "and the chain's joints are 12, 23"
    )


def test_a_table_profile_keeps_its_source_s_name_in_values_and_refusals(tmp_path):
    write_table(tmp_path)
    entries = {
        "delta23sx": {"profile": "table", "table": "pitch.csv"},
        "eps23sy": {"profile": "table", "table": "pitch.csv", "band": 1},
    }
    t = parse(entries, tmp_path=tmp_path, rail_=rail())
    assert (t["delta23sx"].name, t["eps23sy"].name) == ("delta23sx", "eps23sy")
    assert (t["delta23sx"].kind, t["eps23sy"].kind) == ("linear", "angular")
    for extra, message in (
        ({"band": 0}, "[tolerances] eps23sy.band: expected a band greater than zero"),
        ({"band": 1, "distribution": "gauss"}, "[tolerances] eps23sy distribution: expected"),
        ({"band": 1, "coverage": 0}, "[tolerances] eps23sy coverage: expected a positive"),
    ):
        entry = {"eps23sy": {"profile": "table", "table": "pitch.csv", **extra}}
        assert message in refusal(entry, tmp_path=tmp_path, rail_=rail())


@pytest.mark.parametrize("table", ["defaults", "costs"])
def test_a_defaults_or_costs_key_that_is_no_table_names_its_table(table):
    text = refusal({"delta12x": 1}, doc={table: 3})
    assert text == f"study.toml: [{table}]: expected a table, got 3"
