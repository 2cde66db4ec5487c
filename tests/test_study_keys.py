"""Study keys: the free-text notes a tolerance or a joint carries (and that a revision
keeps), "did you mean" for a near-miss name, a field given two ways, and a README that
documents every key the loader accepts."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import pytest

import tolalloc
from tolalloc.errors import StudyError
from tolalloc.study.types import NOTE_KEYS, StudyWarning

ROOT = Path(__file__).resolve().parents[1]
JOINT_56 = 'name = "56"                      # gantry to camera (sensor plane centre)'
BRACKET = (
    JOINT_56,
    'name = "56"\ndescription = "camera bracket"\ndrawing = "LS-2041"\nnote = "bolted"',
)
NOTED = (
    "delta12x = { band = 10, description = 'rail seat', drawing = 'LS-1001' }\n"
    "delta56x = { band = 20, note = 'shimmed at assembly' }\n"
    "eps56x = { band = 30, description = 'flatness of the mounting face' }\n"
    "eps56y = 30\n"
    "eps56z = { value = 3.0, note = 'measured on machine 7' }\n"
    "delta23sx = { band = 5, profile = 'periodic', period_mm = 10.0, drawing = 'THK catalogue' }\n"
)


def notes_of(study, name):
    t = study.tolerances[name]
    return {k: getattr(t, k) for k in NOTE_KEYS}


def test_notes_are_read_and_a_source_inherits_its_joints(with_tolerances):
    study = with_tolerances(NOTED, replace=[BRACKET])
    assert notes_of(study, "delta12x") == {
        "description": "rail seat",
        "drawing": "LS-1001",
        "note": None,
    }
    # Joint 56's three notes, each overridden only where the entry sets its own.
    assert notes_of(study, "delta56x") == {
        "description": "camera bracket",
        "drawing": "LS-2041",
        "note": "shimmed at assembly",
    }
    assert notes_of(study, "eps56x") == {
        "description": "flatness of the mounting face",
        "drawing": "LS-2041",
        "note": "bolted",
    }
    assert notes_of(study, "eps56y") == {
        "description": "camera bracket",
        "drawing": "LS-2041",
        "note": "bolted",
    }
    assert study.tolerances["eps56z"].value == 3.0  # a fixed value takes notes too
    assert study.tolerances["eps56z"].note == "measured on machine 7"
    assert study.tolerances["delta23sx"].drawing == "THK catalogue"
    assert study.tolerances["delta23sx"].profile == "periodic"
    assert study.tolerances["eps56x"].notes == {
        "description": "flatness of the mounting face",
        "drawing": "LS-2041",
        "note": "bolted",
    }


def test_notes_change_no_number(with_tolerances):
    plain = with_tolerances(re.sub(r", (description|drawing|note) = '[^']*'", "", NOTED))
    noted = with_tolerances(NOTED, name="noted.toml", replace=[BRACKET])
    for name, t in plain.tolerances.items():
        assert (t.lower, t.upper, t.distribution, t.value, t.profile) == (
            noted.tolerances[name].lower,
            noted.tolerances[name].upper,
            noted.tolerances[name].distribution,
            noted.tolerances[name].value,
            noted.tolerances[name].profile,
        )
        assert not t.notes


@pytest.mark.parametrize(
    "entry, joint, key",
    [
        ("{ band = 10, description = 3 }", "", "[tolerances] delta12x description"),
        ("{ band = 10, drawing = ['LS', 1] }", "", "[tolerances] delta12x drawing"),
        ("{ value = 2, note = true }", "", "[tolerances] delta12x note"),
        ("10", "\ndrawing = 2041", "[[chain.object]] #1 drawing"),
        ("10", "\ndescription = { a = 1 }", "[[chain.object]] #1 description"),
    ],
)
def test_a_note_that_is_not_text_names_its_key(paper_text, write_study, entry, joint, key):
    text = re.sub(r"^delta12x = .*$", f"delta12x = {entry}", paper_text, flags=re.M)
    text = text.replace('name = "12"', 'name = "12"' + joint, 1)
    path = write_study(text)
    with pytest.raises(StudyError) as info:
        tolalloc.load_study(path)
    assert info.value.path == str(path) and info.value.key == key
    assert "expected a string" in str(info.value)


def test_a_revision_keeps_the_notes(with_tolerances, tmp_path):
    from test_allocation import ONE_POINT

    from tolalloc.analysis.allocation import allocate
    from tolalloc.study.revisions import write_revision

    body = (
        "delta12x = { band = 10, min = 0.5, max = 100, description = 'rail seat', "
        "drawing = 'LS-1001' }\n"
        "eps56y = { band = 10, min = 0.5, max = 100, note = 'shim' }\n"
        "delta56x = 10\n"
    )
    study = with_tolerances(body, replace=[*ONE_POINT, BRACKET])
    result = allocate(study, 0.5, 0.5, 0.99, "rss", samples=2048, seed=3)
    changed = [n for n, t in result.tolerances.items() if t != study.tolerances[n].half_width]
    assert "delta12x" in changed  # a rewritten entry keeps its notes, not just an untouched one
    rev = tolalloc.load_study(write_revision(result, tmp_path / "revB.toml"))
    for name in ("delta12x", "eps56y", "delta56x"):
        assert notes_of(rev, name) == notes_of(study, name), name
    assert rev.tolerances["delta56x"].drawing == "LS-2041"  # still its joint's


def load_error(paper_text, write_study, old, new):
    assert old in paper_text
    with pytest.raises(StudyError) as info:
        tolalloc.load_study(write_study(paper_text.replace(old, new, 1)))
    return str(info.value)


@pytest.mark.parametrize(
    "wrong, meant", [("delta12X", "delta12x"), ("eps65x", "eps56x"), ("eps23Sz", "eps23sz")]
)
def test_an_unknown_source_gets_a_suggestion_and_the_joints(paper_text, write_study, wrong, meant):
    message = load_error(paper_text, write_study, "delta12x = 10", f"{wrong} = 10")
    assert f"[tolerances] {wrong}: unknown source {wrong!r} (did you mean {meant!r}?)" in message
    assert "joints are 12, 23, 23s, 34, 15, 56" in message


def test_a_name_like_no_source_gets_no_suggestion(paper_text, write_study):
    message = load_error(paper_text, write_study, "delta12x = 10", "camera = 10")
    assert "unknown source 'camera';" in message and "did you mean" not in message


@pytest.mark.parametrize(
    "old, new, key, meant",
    [
        ("k1 = 8.64e-3", "k1 = 8.64e-3\nfocal_lenght_mm = 72.0", "[camera]", "focal_length_mm"),
        (
            "delta12x = 10",
            "delta12x = { band = 10, distrib = 'uniform' }",
            "delta12x",
            "distribution",
        ),
        ("delta12x = 10", "delta12x = { band = 10, drawings = 'LS-1' }", "delta12x", "drawing"),
        ("[budget]", "[budgets]\n[budget]", "top level", "budget"),
    ],
)
def test_an_unknown_key_gets_a_suggestion(paper_text, write_study, old, new, key, meant):
    message = load_error(paper_text, write_study, old, new)
    assert key in message and f"(did you mean {meant!r}?)" in message, message


def test_a_field_with_a_grid_and_points_says_so(paper_text, write_study):
    message = load_error(paper_text, write_study, "ny = 11", "ny = 11\npoints = [[0.0, 0.0]]")
    assert "[field]: has both a grid (x_mm, y_mm, nx, ny) and a list of points" in message


def test_a_rail_in_the_camera_branch_scans_x_at_plus_x(paper_text, write_study):
    """The README's claim: object branch q = -x (the paper), camera branch q = +x."""
    import numpy as np

    rail = re.search(r"\[\[chain.object\]\]\nname = \"23s\".*?\n\n", paper_text, re.S).group(0)
    text = paper_text.replace(rail, "").replace(
        '[[chain.camera]]\nname = "56"',
        rail.replace("chain.object", "chain.camera") + '[[chain.camera]]\nname = "56"',
    )
    camera = tolalloc.load_study(write_study(text))
    assert camera.chain.rail[0] == "camera"
    points = np.array([[50.0, 0.0], [-80.0, 10.0], [12.5, -100.0]])
    for study, sign in ((tolalloc.load_study(write_study(paper_text, "p.toml")), -1), (camera, 1)):
        q, _, _ = study.model.camera_points(np.zeros((1, len(study.sources))), points)
        np.testing.assert_allclose(q[0], sign * points[:, 0], atol=1e-12)


# --- the README documents every key the loader accepts -------------------------------


def accepted_keys(monkeypatch, write_study, tmp_path) -> dict[str, set[str]]:
    """Every table's allowed keys, as the loader checks them, over studies that visit
    every kind of table (grid and points fields, each profile, calibration, measurands)."""
    from tolalloc.study.reader import Reader

    seen: dict[str, set[str]] = {}
    real = Reader.keys

    def spy(self, table, allowed, where):
        where = re.sub(r" #\d+$", "", re.sub(r"^\[tolerances\] \w+", "[tolerances] SOURCE", where))
        seen.setdefault(where, set()).update(allowed)
        return real(self, table, allowed, where)

    monkeypatch.setattr(Reader, "keys", spy)
    paper = (ROOT / "studies" / "line_scan_paper.toml").read_text()
    (tmp_path / "pitch.csv").write_text("position_mm,value\n-150,0\n150,1\n")
    table = paper.replace(
        'eps23sy = { band = 5, profile = "polynomial", degree = 2, lock = true }',
        'eps23sy = { profile = "table", table = "pitch.csv", band = 1 }',
    )
    points = re.sub(
        r"\[field\].*?(?=\n\[budget\])", "[field]\npoints = [[0.0, 0.0]]\n", paper, flags=re.S
    )
    with warnings.catch_warnings():  # one point cannot resolve the lead error: it says so
        warnings.simplefilter("ignore", StudyWarning)
        for i, text in enumerate([table, points]):
            tolalloc.load_study(write_study(text, f"s{i}.toml"))
    tolalloc.load_study(ROOT / "studies" / "line_scan_paper_calibrated.toml")
    return seen


def named(key: str, readme: str) -> bool:
    """As `key`, as `key = ...` in a TOML example, or as a table: [key], [[key.x]], [a.key]."""
    k = re.escape(key)
    forms = (rf"`{k}`", rf"^\s*{k} = ", rf"[{{,] {k} = ", rf"\[{k}[\].]", rf"\.{k}\]")
    return any(re.search(f, readme, re.M) for f in forms)


def test_the_readme_documents_every_key_the_loader_accepts(monkeypatch, write_study, tmp_path):
    readme = (ROOT / "README.md").read_text()
    seen = accepted_keys(monkeypatch, write_study, tmp_path)
    for where in ("top level", "[tolerances] SOURCE", "[allocation]", "[revision]", "[field]"):
        assert where in seen, sorted(seen)  # the spy saw the tables it is meant to check
    missing = sorted(
        f"{where}: {key}" for where, keys in seen.items() for key in keys if not named(key, readme)
    )
    assert not missing, "keys the loader accepts but the README never names:\n" + "\n".join(missing)
