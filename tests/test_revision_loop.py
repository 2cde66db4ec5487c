"""Going round the drawing loop from the command line: A -> B -> C (and a second child
D of B), with a review of each and the diffs between them. Checks that every child gets
its own name and report, that the parent's hash is checked (A edited after B was made,
then A gone), and the revision section's numbers against the study files read with
tomllib and against each parent's own review."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import tomllib
import warnings
from html.parser import HTMLParser
from pathlib import Path

import pytest
from conftest import PAPER, ROOT

from tolalloc.study.types import StudyWarning

REVIEW = ("--samples", "2048", "--sobol-samples", "64", "--seed", "2")


class Tables(HTMLParser):
    """The cells of each table with an id, row by row, and the ids on the page."""

    def __init__(self, text):
        super().__init__()
        self.tables, self.ids, self._table, self._row, self._cell = {}, set(), None, None, None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if "id" in attrs:
            self.ids.add(attrs["id"])
        if tag == "table":
            self._table = self.tables.setdefault(attrs.get("id"), [])
        elif tag == "tr" and self._table is not None:
            self._row = []
            self._table.append(self._row)
        elif tag in ("td", "th") and self._row is not None:
            self._cell = []

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append(" ".join("".join(self._cell).split()))
            self._cell = None
        elif tag == "table":
            self._table = self._row = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


def bands(path) -> dict:
    """Half-band of every random source, from the file (tomllib, not tolalloc)."""
    out = {}
    for name, v in tomllib.loads(path.read_text())["tolerances"].items():
        band = v.get("band") if isinstance(v, dict) else v
        if band is not None:
            out[name] = (band[1] - band[0]) / 2 if isinstance(band, list) else float(band)
    return out


def cost(path) -> float:
    """The paper study's costs: 10 / T, or 400 / T^2 where an entry says spotts."""
    doc = tomllib.loads(path.read_text())["tolerances"]
    spotts = {n for n, v in doc.items() if isinstance(v, dict) and "cost" in v}
    return sum(400.0 / t**2 if n in spotts else 10.0 / t for n, t in bands(path).items())


def changes(old, new) -> dict:
    a, b = bands(old), bands(new)
    kinds = ["tighter" if b[n] < a[n] else "looser" if b[n] > a[n] else "same" for n in b]
    return {k: kinds.count(k) for k in set(kinds)}


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A, its child B, and B's two children C (at 1.2 px) and D (at 1.3 px), all by
    ``allocate --out revs/`` (made once: the allocations are the slow part)."""
    from typer.testing import CliRunner

    from tolalloc.cli import app

    runner, tmp_path = CliRunner(), tmp_path_factory.mktemp("loop")

    def cli(*args):
        return runner.invoke(app, [str(a) for a in args])

    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path)
        return _make(cli, tmp_path)


@pytest.fixture
def loop(made, monkeypatch):
    """The revisions, in a fresh copy (a test may edit them); the reviews' default
    reports go to its folder's reports/."""
    folder = made["A"].parent
    copy = Path(tempfile.mkdtemp(dir=folder.parent)) / "loop"
    shutil.copytree(folder, copy)
    monkeypatch.chdir(copy)
    return {k: copy / p.relative_to(folder) for k, p in made.items()}


def _make(cli, tmp_path):
    text = PAPER.read_text().replace("enabled = true", "enabled = false")  # reviews: no allocation
    (tmp_path / "A.toml").write_text(text.replace("samples = 16384", "samples = 2048"))
    files = {"A": tmp_path / "A.toml"}
    for child, parent, budget in (("B", "A", "1.5"), ("C", "B", "1.2"), ("D", "B", "1.3")):
        r = cli("allocate", files[parent], "--budget-x", budget, "--budget-y", budget,
                "--samples", "2048", "--out", "revs/", "--json")  # fmt: skip
        assert r.exit_code == 0, r.output
        files[child] = tmp_path / "revs" / f"line_scan_paper_rev{child}.toml"
        assert json.loads(r.stdout)["out"] == str(files[child].relative_to(tmp_path))
        if child == "C":
            c_bytes = files["C"].read_bytes()
    assert files["C"].read_bytes() == c_bytes  # D did not replace C
    return files


def review(cli, path):
    """The review's JSON, its warnings (the command prints each on one line) and its report."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = cli("review", path, *REVIEW, "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    said = " ".join(str(w.message) for w in caught if issubclass(w.category, StudyWarning))
    return d, said, Tables(Path(d["report"]).read_text())


def test_three_revisions_with_reviews_and_diffs(loop, cli):
    import hashlib

    heads = {k: tomllib.loads(p.read_text()) for k, p in loop.items()}
    # Names: each child its own name, revision and report.
    for k in "BCD":
        assert heads[k]["study"]["name"] == f"line_scan_paper_rev{k}"
        assert heads[k]["study"]["revision"] == k
    assert heads["B"]["study"]["parent"] == "../A.toml"
    assert (
        heads["C"]["study"]["parent"]
        == heads["D"]["study"]["parent"]
        == ("line_scan_paper_revB.toml")
    )
    assert heads["C"]["revision"]["parent_revision"] == "B"
    assert heads["C"]["revision"]["parent_sha256"] == (
        hashlib.sha256(loop["B"].read_bytes()).hexdigest()
    )
    reviews = {k: review(cli, loop[k]) for k in "ABCD"}
    reports = sorted(p.name for p in Path("reports").glob("*.html"))
    assert reports == ["line_scan_paper.html"] + [f"line_scan_paper_rev{k}.html" for k in "BCD"]
    a, _, page_a = reviews["A"]
    assert "revision" not in a and "diff" not in page_a.ids
    for child, parent in (("B", "A"), ("C", "B"), ("D", "B")):
        d, said, page = reviews[child]
        rv, own = d["revision"], reviews[parent][0]
        assert rv["parent_state"] == "same" and rv["parent_check"] is None
        assert not said and "parent-check" not in page.ids
        p, c = rv["parent"], rv["revision"]
        assert (p["revision"], c["revision"]) == (parent, child)
        # This revision's column is its own review.
        assert (c["yield"], c["yield_ci"], c["verdict"]) == (
            d["yield"],
            d["yield_ci"],
            d["verdict"],
        )
        assert {x: c["worst_px"][x]["max"] for x in "xy"} == d["worst_px"]
        assert {x: c["worst_px"][x]["p99_73"] for x in "xy"} == d["p99_73_px"]
        # The parent's column: its worst errors do not depend on the budget, so they are
        # those of the parent's own review (same seed and machines); at this revision's
        # tighter budget it yields no more than at its own.
        assert {x: p["worst_px"][x]["max"] for x in "xy"} == own["worst_px"]
        assert {x: p["worst_px"][x]["p99_73"] for x in "xy"} == own["p99_73_px"]
        assert p["yield"] < own["yield"]
        for side in (p, c):
            lo, hi = side["yield_ci"]
            rule = "meets" if lo >= 0.9973 else "misses" if hi < 0.9973 else "marginal"
            assert side["verdict"] == rule
        budget = float(heads[child]["budget"]["x_px"])
        assert rv["judged_at"] == [budget, budget] == c["budget_px"]
        assert p["budget_px"] == [heads[parent]["budget"]["x_px"]] * 2
        assert p["cost"] == pytest.approx(cost(loop[parent]), rel=1e-12)
        assert c["cost"] == pytest.approx(cost(loop[child]), rel=1e-12)
        assert rv["changes"] == changes(loop[parent], loop[child])
        # The report's section says the same.
        rows = {r[0]: r[1:] for r in page.tables["revision-table"][1:]}
        assert rows["verdict"] == [p["verdict"].upper(), c["verdict"].upper()]
        assert rows["yield (95 % interval)"][0].startswith(f"{100 * p['yield']:.2f} %")
        assert rows["cost"] == [f"{p['cost']:.4g}", f"{c['cost']:.4g}"]
        assert rows["worst x error, 99.73 % / max [px]"][1] == (
            f"{c['worst_px']['x']['p99_73']:.3g} / {c['worst_px']['x']['max']:.3g}"
        )
        old, new = bands(loop[parent]), bands(loop[child])
        listed = {r[0]: r for r in page.tables["diff-table"][1:]}
        assert set(listed) == {n for n in new if new[n] != old[n]}
        for name, r in listed.items():
            assert (float(r[2]), float(r[3])) == (old[name], new[name])
            assert r[4] == ("tighter" if new[name] < old[name] else "looser")
    # Diffs: every changed source, no NaN; B -> C and B -> D differ.
    for x, y in (("A", "B"), ("B", "C"), ("B", "D"), ("C", "D")):
        r = cli("diff", loop[x], loop[y], "--json")
        assert r.exit_code == 0 and "warning" not in r.stderr, r.output
        got = {s["name"]: s["change"] for s in json.loads(r.stdout)["sources"]}
        old, new = bands(loop[x]), bands(loop[y])
        assert {n for n, c in got.items() if c != "same"} == {n for n in new if new[n] != old[n]}
        text = cli("diff", loop[x], loop[y]).output
        assert "nan" not in text.lower() and f"(rev {x})" in text and f"(rev {y})" in text


def test_an_edited_or_missing_parent_is_said(loop, cli, tmp_path):
    a, b = loop["A"], loop["B"]
    changed = {n for n, t in bands(b).items() if t != bands(a)[n]}
    # A edited after B was made from it: its delta12x now says what B says.
    a.write_text(a.read_text().replace("delta12x = 10", f"delta12x = {bands(b)['delta12x']:g}"))
    assert "delta12x" in changed
    d, said, page = review(cli, b)
    rv = d["revision"]
    assert rv["parent_state"] == "changed" and "edited after revision B" in rv["parent_check"]
    assert rv["parent_check"] in said and "parent-check" in page.ids
    # The comparison is with A as it is now (the warning says the list includes A's
    # edits): delta12x is no longer listed.
    assert {r[0] for r in page.tables["diff-table"][1:]} == changed - {"delta12x"}
    with pytest.warns(StudyWarning, match="edited after revision B"):
        data = json.loads(cli("diff", a, b, "--json").stdout)
    assert data["parent_check"] == rv["parent_check"]
    shown = subprocess.run(
        [sys.executable, "-m", "tolalloc", "diff", str(a), str(b)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert shown.returncode == 0
    assert [s for s in shown.stderr.splitlines() if s] == [f"warning: {rv['parent_check']}"]
    assert review(cli, loop["C"])[0]["revision"]["parent_state"] == "same"  # B is untouched
    shutil.move(a, tmp_path / "elsewhere.toml")
    d, said, page = review(cli, b)
    assert d["revision"]["parent_state"] == "missing" and "cannot be read" in said
    html = Path(d["report"]).read_text()  # it once opened with "The parent has changed."
    assert "<b>The parent cannot be read.</b>" in html and "parent has changed" not in html
    assert "diff-error" in page.ids and "revision-table" not in page.tables


def test_the_name_is_chosen_before_the_allocation_runs(cli, tmp_path, monkeypatch):
    """An --out that would overwrite fails at once, before any computation."""
    from tolalloc.analysis import allocation

    def never(*args, **kwargs):
        raise AssertionError("the allocation ran")

    monkeypatch.setattr(allocation, "allocate", never)
    taken = tmp_path / "taken.toml"
    taken.write_text("anything")
    r = cli("allocate", PAPER, "--budget-x", "1.5", "--out", taken)
    assert r.exit_code == 2 and "--out" in r.stderr and "never overwritten" in r.stderr
    assert taken.read_text() == "anything"


def test_the_report_of_a_revision_shows_its_recorded_status(loop, cli):
    """A revision written from an unverified allocation said nothing of it in its review."""
    import re

    b = loop["B"]
    record = tomllib.loads(b.read_text())["revision"]
    d, _, _ = review(cli, b)
    html = Path(d["report"]).read_text()
    said = re.search(r'id="recorded-status">(.*?)</p>', html, re.S)[1]
    assert ("verified its bands" in said) == (record["status"] == "verified")
    text = b.read_text().replace(f'status = "{record["status"]}"', 'status = "unverified"')
    b.write_text(text)
    d, _, _ = review(cli, b)
    said = re.search(r'id="recorded-status">(.*?)</p>', Path(d["report"]).read_text(), re.S)[1]
    lo, hi = (f"{100 * v:.2f} %" for v in record["verdict_ci"])
    assert "<b>unverified</b>" in said and f"interval {lo} to {hi}" in said
