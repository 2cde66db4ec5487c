"""The report in a reviewer's hands, in headless Chromium: every sortable column
sorts by its value, and the printed A4 document keeps headings with their text."""

from __future__ import annotations

import io
import os
import re
from pathlib import Path

import pytest
from conftest import CHROMIUM
from conftest import CHROMIUM_ARGS as ARGS

import tolalloc
from tolalloc.report.review import run_review

MAX_PAGES = 10  # 10 (described sources) since tables fit the page: 7 when they overflowed,
# and the browser shrank the whole document to fit them (to about 65 %); 11 before issue 13


def _need(module, what):
    try:
        __import__(module)
    except ImportError:
        return [what]
    return []


@pytest.fixture(scope="module")
def browser_page(tmp_path_factory):
    missing = [] if Path(CHROMIUM).exists() else ["Debian's chromium"]
    missing += _need("playwright.sync_api", "playwright") + _need("pypdf", "pypdf")
    if missing:
        reason = "needs " + " and ".join(missing)
        if os.environ.get("CI"):
            pytest.fail(reason + "; CI must run it (see .ci/run)")
        pytest.skip(reason)
    from playwright.sync_api import sync_playwright
    from test_report_drawings import described_text

    folder = tmp_path_factory.mktemp("print")
    study_path = folder / "line_scan_paper.toml"
    # Described sources: the widest tables (description, drawing and note columns).
    study_path.write_text(described_text())
    review = run_review(tolalloc.load_study(study_path), samples=4096, sobol_samples=64, seed=5)
    html = folder / "report.html"
    html.write_text(review.to_html())
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.goto(html.as_uri())
        yield page
        browser.close()


def _value(text: str):
    """The sort key a reader expects, parsed independently of sort.js."""
    text = text.replace("\u2212", "-").replace("\u00b1", " ").replace("+-", " ")
    if not re.match(r"^[\s<>~(]*[-+]?\.?\d", text):
        return (1, text)  # a name such as delta12x is text, not 12
    nums = re.findall(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", text)
    return (0, tuple(float(n) for n in nums)) if nums else (1, text)


def _column(page, table, col):
    sel = f"#{table} tbody tr td:nth-child({col + 1})"
    return page.eval_on_selector_all(
        sel,
        "els => els.map(e => e.dataset.value !== undefined"
        " ? e.dataset.value : e.textContent.trim())",
    )


def test_every_column_of_every_table_sorts_by_value(browser_page):
    page = browser_page
    tables = page.eval_on_selector_all("table.sortable", "els => els.map(e => e.id)")
    assert {"tolerance-table", "ranking-table", "allocation-table", "chain-table"} <= set(tables)
    heads = page.eval_on_selector_all("#tolerance-table th", "els => els.map(e => e.textContent)")
    assert {"description", "drawing", "note"} <= set(heads)
    checked = 0
    for table in tables:
        n = page.eval_on_selector_all(f"#{table} thead th", "els => els.length")
        for col in range(n):
            header = f"#{table} thead th:nth-child({col + 1})"
            page.click(header)
            up = _column(page, table, col)
            numeric = [_value(v) for v in up if _value(v)[0] == 0]
            assert [_value(v) for v in up[: len(numeric)]] == sorted(numeric), (table, col, up)
            text = up[len(numeric) :]
            assert all(_value(v)[0] == 1 for v in text), (table, col, up)
            if col == 0:  # names: alphabetical
                assert text == sorted(text), (table, up)
            page.click(header)
            down = _column(page, table, col)
            rev = [_value(v) for v in down[: len(numeric)]]
            assert rev == sorted(numeric, reverse=True), (table, col, down)
            checked += 1
    assert checked >= 30


def test_band_column_sorts_by_half_width_not_as_text(browser_page):
    page = browser_page
    col = page.eval_on_selector_all(
        "#tolerance-table thead th", "els => els.map(e => e.textContent.trim())"
    ).index("band")
    page.click(f"#tolerance-table thead th:nth-child({col + 1})")
    bands = _column(page, "tolerance-table", col)
    widths = [float(b.replace("+-", "")) for b in bands if b.startswith("+-")]
    assert widths == sorted(widths) and widths[0] < 10 < widths[-1]  # text order: 10, 20, 3, 30, 5


def test_print_keeps_headings_with_their_text(browser_page):
    from pypdf import PdfReader

    page = browser_page
    headings = {
        h
        for h in page.eval_on_selector_all(
            "h1, h2, h3", "els => els.map(e => e.textContent.trim())"
        )
    }
    pdf = PdfReader(io.BytesIO(page.pdf(format="A4", print_background=True)))
    assert 3 <= len(pdf.pages) <= MAX_PAGES
    stranded = []
    for number, sheet in enumerate(pdf.pages, 1):
        lines = [s.strip() for s in sheet.extract_text().splitlines() if s.strip()]
        assert lines, f"page {number} is empty"
        if lines[-1] in headings:
            stranded.append((number, lines[-1]))
    assert stranded == []
    last = [s.strip() for s in pdf.pages[-1].extract_text().splitlines() if s.strip()]
    assert "Provenance" in last and any(s.startswith("date") for s in last)  # not split


def test_printed_tables_fit_the_page_with_long_notes(browser_page, tmp_path):
    """Text cells kept on one line (print CSS) pushed the Sobol table's last columns and a
    long note off an A4 page; text now wraps, numbers stay whole."""
    from test_report_drawings import described_text

    long = "checked on the CMM after anodising; shims allowed up to 0.05 mm per AI-77 " * 2
    text = described_text().replace("scraped after welding", long.strip())
    text = text.replace('description = "camera bracket"', f'description = "{long.strip()}"')
    path = tmp_path / "line_scan_paper.toml"
    path.write_text(text)
    review = run_review(tolalloc.load_study(path), samples=2048, sobol_samples=64, seed=5)
    html = tmp_path / "report.html"
    html.write_text(review.to_html())
    page = browser_page.context.browser.new_page()
    page.set_viewport_size({"width": 703, "height": 900})  # A4's width less the 12 mm margins
    page.goto(html.as_uri())
    page.emulate_media(media="print")
    width = page.evaluate("document.body.clientWidth")
    rights = page.eval_on_selector_all(
        "table", "ts => ts.map(t => [t.id, Math.ceil(t.getBoundingClientRect().right)])"
    )
    assert rights and all(right <= width + 1 for _, right in rights), (width, rights)
    page.close()
