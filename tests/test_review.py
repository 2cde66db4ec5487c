"""The design review: report structure (parsed), determinism, files, and a real
browser (headless Chromium) loading the report."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tomllib
from html.parser import HTMLParser
from pathlib import Path

import pytest
from conftest import CHROMIUM, CHROMIUM_ARGS

import tolalloc
from tolalloc.report.review import run_review

FAST = [("samples = 16384", "samples = 2048")]
SECTIONS = ["summary", "machine", "sources", "montecarlo", "allocation", "provenance"]


class Outline(HTMLParser):
    """Tags, ids, attributes and text of a page, from the standard HTML parser."""

    def __init__(self, text):
        super().__init__()
        self.ids, self.tags, self.attrs, self.stack = {}, [], [], []
        self.figures, self.text = [], []
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        self.tags.append(tag)
        self.attrs += [(tag, k, v) for k, v in attrs.items()]
        if "id" in attrs:
            self.ids[attrs["id"]] = tag
        if tag == "figure":
            self.figures.append({"id": attrs.get("id"), "svg": 0})
        if tag == "svg" and "figure" in self.stack:
            self.figures[-1]["svg"] += 1
        if tag not in ("meta", "br", "img", "path", "use", "rect", "circle", "line", "stop"):
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if tag in self.stack:
            while self.stack and self.stack.pop() != tag:
                pass

    def handle_data(self, data):
        self.text.append(data)


def study_text(paper_text, parent=None):
    text = paper_text
    for old, new in FAST:
        text = text.replace(old, new)
    if parent:
        text = text.replace('revision = "A"', f'revision = "B"\nparent = "{parent}"')
    return text


@pytest.fixture(scope="module")
def review_html(tmp_path_factory):
    from conftest import PAPER

    folder = tmp_path_factory.mktemp("review")
    path = folder / "line_scan_paper.toml"
    path.write_text(study_text(PAPER.read_text()))
    study = tolalloc.load_study(path)
    review = run_review(study, samples=4096, sobol_samples=64, seed=3)
    return review, review.to_html(), folder


def test_every_section_and_figure_is_there(review_html):
    review, html, _ = review_html
    page = Outline(html)
    for section in SECTIONS:
        assert page.ids.get(section) == "section", section
    assert "diff" not in page.ids  # no parent
    figures = {f["id"]: f["svg"] for f in page.figures}
    assert set(figures) == {
        "fig-shares",
        "fig-sobol",
        "fig-simulation",
        "fig-band-yield",
        "fig-bands",
        "fig-sweep",
    }
    assert all(n == 1 for n in figures.values()), figures
    for table in (
        "chain-table",
        "tolerance-table",
        "ranking-table",
        "mc-table",
        "allocation-table",
    ):
        assert page.ids.get(table) == "table"
    text = " ".join(page.text)
    assert review.verdict.upper() in text
    for name in review.top_sources():
        assert name in text
    assert hashlib.sha256(review.study.path.read_bytes()).hexdigest() in text


def test_report_shows_numbers_computed_outside_tolalloc(review_html):
    """The report's numbers against the study file read with tomllib and the paper."""
    review, html, _ = review_html
    doc = tomllib.loads(review.study.path.read_text())
    # Cost: reciprocal B / T (B = 10) by default, Spotts B / T^2 (B = 400) where given,
    # every random band, the locked rail (23s) included.
    cost = 0.0
    for value in doc["tolerances"].values():
        band = value["band"] if isinstance(value, dict) else value
        spotts = isinstance(value, dict) and value.get("cost", {}).get("model") == "spotts"
        cost += 400.0 / band**2 if spotts else 10.0 / band
    card = re.search(r'cost \(study cost units\)</div><div class="v">([^<]+)</div>', html)
    assert float(card.group(1)) == pytest.approx(cost, rel=1e-3)
    # Every band as drawn.
    page = Outline(html)
    cells = " ".join(page.text)
    for name, value in doc["tolerances"].items():
        band = value["band"] if isinstance(value, dict) else value
        assert re.search(rf"{name}\s*\+-{band:g}\b", cells), name
    # Fig. 5: eps15y's share of the angular x group is 30.95 % in the paper.
    row = re.search(r"<tr><td>eps15y</td><td>([0-9.]+)</td>", html)
    assert float(row.group(1)) == pytest.approx(30.95, abs=0.1)
    # Provenance: the samples asked for, the seed, the study's bytes.
    assert re.search(r"<dt>samples</dt><dd>4096</dd>", html)
    assert re.search(r"<dt>seed</dt><dd>3</dd>", html)


def test_no_external_url(review_html):
    _, html, _ = review_html
    page = Outline(html)
    assert "link" not in page.tags and "img" not in page.tags and "iframe" not in page.tags
    for tag, key, value in page.attrs:
        if key in ("href", "src", "xlink:href", "action", "data"):
            assert value.startswith(("#", "data:")), (tag, key, value)
        if key.startswith("xmlns"):
            continue  # a namespace name, never fetched
        assert "http://" not in (value or "") and "https://" not in (value or ""), (tag, key, value)
    for style in [t for t in page.text if "url(" in t]:
        assert "http" not in style


def test_same_study_and_seed_same_report_but_the_date(review_html):
    review, html, _ = review_html
    again = run_review(review.study, samples=4096, sobol_samples=64, seed=3).to_html()
    differ = [(a, b) for a, b in zip(html.splitlines(), again.splitlines(), strict=True) if a != b]
    assert all('id="report-date"' in a for a, _ in differ), differ[:2]
    import datetime

    from tolalloc.report.html import render

    dated = render(review, datetime.date(2020, 1, 2))
    assert '<dd id="report-date">2020-01-02</dd>' in dated
    assert dated.replace("2020-01-02", "X") == html.replace(datetime.date.today().isoformat(), "X")


def test_review_command_writes_the_default_report(cli, paper_text, tmp_path, monkeypatch):
    study = tmp_path / "s.toml"
    study.write_text(study_text(paper_text))
    monkeypatch.chdir(tmp_path)
    result = cli("review", study, "--samples", "2048", "--sobol-samples", "64", "--json")
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    report = tmp_path / "reports" / "line_scan_paper.html"
    assert Path(out["report"]) == Path("reports/line_scan_paper.html") and report.exists()
    assert out["verdict"] in ("meets", "misses", "marginal")
    assert {"yield", "yield_ci", "worst_px", "top_sources", "allocation"} <= set(out)
    # An output folder that does not exist is created.
    nested = tmp_path / "a" / "b" / "r.html"
    assert (
        cli("review", study, "-o", nested, "--samples", "2048", "--sobol-samples", "64").exit_code
        == 0
    )
    assert nested.exists() and not list(nested.parent.glob(".*.tmp"))


def test_bad_study_writes_no_report(cli, paper_text, tmp_path, monkeypatch):
    bad = tmp_path / "bad.toml"
    bad.write_text(paper_text.replace("focal_length_mm = 72.0", "focal_length_mm = -1"))
    monkeypatch.chdir(tmp_path)
    result = cli("review", bad)
    assert (
        result.exit_code == 2
        and "focal_length_mm" in result.output
        and "Traceback" not in result.output
    )
    assert not (tmp_path / "reports").exists()


def test_an_interrupted_run_leaves_the_old_report(cli, paper_text, tmp_path, monkeypatch):
    study = tmp_path / "s.toml"
    study.write_text(study_text(paper_text))
    report = tmp_path / "old.html"
    previous = '<!DOCTYPE html>\n<meta name="generator" content="tolalloc">the previous report'
    report.write_text(previous)
    import tolalloc.files as files

    def interrupt(fd):
        raise KeyboardInterrupt  # as if Ctrl-C came while the new report was being written

    monkeypatch.setattr(files.os, "fsync", interrupt)
    with pytest.raises(KeyboardInterrupt):
        files.write_atomic(report, "<html>new</html>" * 1000, overwrite=True)
    monkeypatch.undo()
    assert report.read_text() == previous
    assert not list(tmp_path.glob(".*.tmp"))
    # An uninterrupted run replaces it.
    assert (
        cli("review", study, "-o", report, "--samples", "2048", "--sobol-samples", "64").exit_code
        == 0
    )
    assert report.read_text().startswith("<!DOCTYPE html>")


def test_a_revision_gets_a_diff_section(paper_text, tmp_path):
    from conftest import PAPER

    rev = tmp_path / "revB.toml"
    rev.write_text(
        study_text(paper_text, parent=str(PAPER)).replace("delta12x = 10", "delta12x = 4")
    )
    review = run_review(tolalloc.load_study(rev), samples=2048, sobol_samples=64)
    page = Outline(review.to_html())
    assert page.ids.get("diff") == "section" and page.ids.get("diff-table") == "table"
    changed = review.diff.set_index("name").loc["delta12x"]
    assert changed.old_band == 10 and changed.new_band == 4 and changed.change == "tighter"


def browser_or_skip():
    missing = []
    if not Path(CHROMIUM).exists():
        missing.append("Debian's chromium (apt-get install chromium)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing.append("playwright (pip install playwright)")
    if missing:
        reason = "browser test needs " + " and ".join(missing)
        if os.environ.get("CI"):
            pytest.fail(reason + "; CI must run it (see .ci/run)")
        pytest.skip(reason)


def test_report_in_a_real_browser(review_html):
    browser_or_skip()
    from playwright.sync_api import sync_playwright

    review, html, folder = review_html
    page_path = folder / "report.html"
    page_path.write_text(html)
    shot = Path(os.environ.get("TOLALLOC_SCREENSHOT", folder / "report.png"))
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        errors, requests = [], []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("request", lambda r: requests.append(r.url))
        page.goto(page_path.as_uri())
        sizes = page.eval_on_selector_all(
            "figure svg",
            "els => els.map(e => e.getBoundingClientRect()).map(r => [r.width, r.height])",
        )
        assert len(sizes) == 6 and all(w > 100 and h > 100 for w, h in sizes), sizes
        names = "#tolerance-table tbody tr td:first-child"
        before = page.eval_on_selector_all(names, "els => els.map(e => e.textContent)")
        page.click("#tolerance-table thead th:nth-child(1)")
        after = page.eval_on_selector_all(names, "els => els.map(e => e.textContent)")
        assert after == sorted(before) and after != before
        page.click("#tolerance-table thead th:nth-child(1)")
        assert page.eval_on_selector_all(names, "els => els.map(e => e.textContent)") == sorted(
            before, reverse=True
        )
        page.screenshot(path=str(shot), full_page=True)
        browser.close()
    assert errors == []
    assert all(u.startswith(("file:", "data:")) for u in requests), requests
    assert shot.stat().st_size > 10_000
    shutil.copy(shot, folder / "kept.png")


def test_review_reports_an_infeasible_allocation(paper_text, tmp_path):
    path = tmp_path / "tight.toml"
    path.write_text(study_text(paper_text).replace("x_px = 2.0", "x_px = 0.1"))
    review = run_review(tolalloc.load_study(path), samples=2048, sobol_samples=64)
    assert review.allocation is None and "binding" in review.allocation_error
    page = Outline(review.to_html())
    assert page.ids.get("allocation-error") == "pre" and "fig-bands" not in page.ids
    assert review.to_dict()["allocation"]["status"] == "infeasible"


def test_review_without_allocation(paper_text, tmp_path):
    path = tmp_path / "plain.toml"
    path.write_text(study_text(paper_text).replace("enabled = true", "enabled = false"))
    review = run_review(tolalloc.load_study(path), samples=2048, sobol_samples=64)
    page = Outline(review.to_html())
    assert "allocation" not in page.ids and {"summary", "sources", "montecarlo"} <= set(page.ids)
    assert "allocation" not in review.to_dict()


def test_an_unverified_allocation_is_not_summarised_as_meeting_the_budget(review_html):
    """The same review with its allocation's verdict turned (status unverified, the runs
    undecided or failed, as a run that reached its maximum sample size is): the summary
    and the runs' table say so; they once said "meets the budget" and "below target"."""
    from dataclasses import replace

    review, html, _ = review_html
    a = review.allocation
    assert a.status == "verified" and 'id="allocation-summary"' in html
    assert "meets the budget at" in html
    verdicts = ["undecided" if k % 2 == 0 else "fail" for k in range(len(a.attempts))]
    runs = [replace(t, passed=False, decision=d) for t, d in zip(a.attempts, verdicts, strict=True)]
    turned = replace(review, allocation=replace(a, status="unverified", attempts=runs))
    page = turned.to_html()
    summary = page.split('id="allocation-summary"')[1].split("</p>")[0]
    assert "meets the budget" not in summary and "<b>unverified</b>" in summary
    lo, hi = (f"{100 * v:.2f} %" for v in a.verdict_ci)
    assert f"interval {lo} to {hi}" in summary
    assert page.count(">undecided") == (len(runs) + 1) // 2  # the verification runs' table
    assert page.count(">below target") == len(runs) // 2
    # the allocation's own paragraph and the cost figure's legend said "verified" too
    section = page.split("Status <b>")[1].split("</p>")[0]
    assert section.startswith("unverified</b>: the final run's yield")
    assert "verified yield" not in section and "stops as soon as" not in section
    assert "proposed (unverified, rounded)" in page and "proposed (verified" not in page
    assert "proposed (verified, rounded)" in html


def test_the_verdict_card_reads_as_a_sentence(review_html):
    from unittest import mock

    review, html, _ = review_html
    card = html.split('id="verdict">')[1].split("<")[0]
    assert card == {"meets": "MEETS the budget", "misses": "MISSES the budget"}[review.verdict]
    with mock.patch.object(type(review), "verdict", property(lambda self: "marginal")):
        page = review.to_html()  # the target inside the yield's interval
    assert page.split('id="verdict">')[1].split("<")[0] == "MARGINAL"


def test_the_s1_sums_say_how_they_are_taken(review_html):
    """The report's sums counted negative S1 as 0 without saying so, and so disagreed with
    the plain sum of sobol --json's indices."""
    import re

    review, html, _ = review_html
    records = review.sobol.to_dict()["indices"]
    sums = {d: sum(max(r["S1"], 0.0) for r in records if r["output"] == d) for d in "xy"}
    said = re.search(r"S1 sums to ([\d.]+) \(x\) and ([\d.]+) \(y\), negative estimates", html)
    assert said, "the sentence is gone"
    assert [float(v) for v in said.groups()] == [round(sums["x"], 2), round(sums["y"], 2)]
    assert "counted as 0" in html
