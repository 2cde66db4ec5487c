"""The report says which drawing to change: sources named with their description and
drawing, the allocation's change list per drawing, the rankings' disagreements, the
yield-against-band figure in drawing and cost units, and the allocation's costs."""

from __future__ import annotations

import re
import tomllib

import numpy as np
import pytest
from conftest import PAPER, one_point_text
from test_review import FAST, Outline

import tolalloc
from tolalloc.report import html as report_html
from tolalloc.report import plots
from tolalloc.report.review import run_review

# One field point, only translations: every x translation moves the point's image by
# the same px per um (a rigid shift), so the first-order variance shares in x are the
# bands' squares over their sum, and likewise in y.
X_BANDS = {"delta12x": 50, "delta15x": 40, "delta23x": 30, "delta56x": 20, "delta34x": 10}
Y_BANDS = {"delta12y": 45, "delta15y": 35, "delta23y": 25, "delta56y": 15, "delta34y": 5}
# eps12z turns the object about z through the point, so to first order it moves it
# nowhere; but after delta34y has moved the point off the axis, the turn moves it in x
# by eps12z * delta34y: an interaction the Jacobian at the point cannot see, here
# larger (sigma 0.032 rad x 1 mm = 32 um) than any x translation (sigma <= 17 um).
INTERACTION = {
    "eps12z": '{ band = 20000, description = "rail seat squareness", drawing = "LS-1001" }',
    "delta34y": "3000",
}


def linear_review(write_study, paper_text, extra=None, sobol_samples=512):
    lines = {k: str(v) for k, v in (X_BANDS | Y_BANDS).items()} | (extra or {})
    body = "".join(f"{k} = {v}\n" for k, v in lines.items())
    text = one_point_text(paper_text, 100.0, body, 100.0).replace(
        "enabled = true", "enabled = false"
    )
    study = tolalloc.load_study(write_study(text))
    return run_review(study, samples=2048, sobol_samples=sobol_samples, seed=1)


def test_linear_study_shares_are_the_bands_and_the_rankings_agree(write_study, paper_text):
    # eps15y tilts the camera: the most sensitive angular source (Fig. 5 puts it first
    # of its group whatever its band), but at +-0.5 arcsec it moves the image least.
    review = linear_review(write_study, paper_text, {"eps15y": "0.5"})
    shares = dict(zip(review.study.sources, review.first_order_shares().T, strict=True))
    for d, bands in enumerate((X_BANDS, Y_BANDS)):
        first = next(iter(bands))
        for name, band in bands.items():
            ratio = shares[name][d] / shares[first][d]
            assert ratio == pytest.approx(band**2 / bands[first] ** 2, rel=1e-9), name
    assert 0 < shares["eps15y"][0] < 1e-3 and shares["eps15y"][1] == 0
    fig5 = review.sensitivity.query("direction == 'x' and kind == 'angular'")
    assert fig5.sort_values("share_pct").name.iloc[-1] == "eps15y"
    assert review.rank_disagreements() == []
    assert review.rank_disagreements(gap=1) == []  # not even by two places
    page = " ".join(Outline(review.to_html()).text)
    assert "agree on the top sources" in page


def test_an_interaction_the_jacobian_cannot_see_is_named(write_study, paper_text):
    review = linear_review(write_study, paper_text, INTERACTION)
    found = {(r["direction"], r["name"]): r for r in review.rank_disagreements()}
    assert set(found) == {("x", "eps12z"), ("x", "delta34y")}
    st = review.sobol.to_pandas().query("output == 'x'").set_index("name").ST
    for name in ("eps12z", "delta34y"):
        r = found["x", name]
        # No first-order share in x: the 5 x translations come first, the 6 others tie.
        assert (r["first_order_rank"], r["first_order_tied_to"], r["share"]) == (6, 11, 0.0)
        assert r["st_rank"] <= 2 and st[name] > st["delta12x"]
    notes = review.disagreements()
    assert any(
        n.startswith("x: eps12z (rail seat squareness, LS-1001) ranks 6-11 (tied)") for n in notes
    ), notes
    # Fewer places than the gap: not a disagreement.
    assert review.rank_disagreements(gap=5) == []
    assert review.to_dict()["rank_disagreements"] == review.rank_disagreements()


def described_text():
    """The paper study with the camera bracket's joint and one source described."""
    text = PAPER.read_text()
    for old, new in FAST:
        text = text.replace(old, new)
    joint = 'name = "56"                      # gantry to camera (sensor plane centre)\n'
    assert joint in text
    text = text.replace(joint, joint + 'description = "camera bracket"\ndrawing = "LS-2040"\n')
    source = "eps56x = { band = 30, cost"
    assert source in text
    return text.replace(
        source,
        'eps56x = { band = 30, description = "mounting face flatness", drawing = "LS-2041", '
        'note = "scraped after welding", cost',
    )


@pytest.fixture(scope="module")
def described(tmp_path_factory):
    path = tmp_path_factory.mktemp("drawings") / "line_scan_paper.toml"
    path.write_text(described_text())
    review = run_review(tolalloc.load_study(path), samples=2048, sobol_samples=64, seed=2)
    return review, review.to_html()


def _rows(html, table):
    body = re.search(rf'<table[^>]*id="{table}">.*?<tbody>(.*?)</tbody>', html, re.S).group(1)
    return [
        [re.sub(r"<[^>]+>", "", c).strip() for c in re.findall(r"<td[^>]*>(.*?)</td>", row, re.S)]
        for row in re.findall(r"<tr>(.*?)</tr>", body, re.S)
    ]


def test_every_table_names_the_drawing(described):
    review, html = described
    tol = {r[0]: r for r in _rows(html, "tolerance-table")}
    # The source's own text, else its joint's: read from the file itself.
    assert tol["eps56x"][3:6] == ["mounting face flatness", "LS-2041", "scraped after welding"]
    assert tol["delta56x"][3:6] == ["camera bracket", "LS-2040", ""]
    assert tol["eps15x"][3:6] == ["", "", ""]
    ranking = {r[0]: r for r in _rows(html, "ranking-table")}
    assert ranking["eps56y"][1] == "camera bracket, LS-2040"
    assert ranking["eps56x"][1] == "mounting face flatness, LS-2041"
    alloc = {r[0]: r for r in _rows(html, "allocation-table")}
    assert alloc["delta56z"][1] == "camera bracket, LS-2040" and alloc["eps12x"][1] == ""
    card = re.search(r'id="top-sources">(.*?)</div></div>', html, re.S).group(1)
    assert '<div class="part">eps56x: mounting face flatness, LS-2041</div>' in card


def test_the_change_list_goes_drawing_by_drawing(described):
    review, html = described
    doc = tomllib.loads(described_text())["tolerances"]
    drawn = {n: (v["band"] if isinstance(v, dict) else v) for n, v in doc.items()}
    proposed = review.allocation.tolerances
    changed = [n for n in review.study.sources if n in proposed and proposed[n] != drawn[n]]
    block = re.search(r'id="change-list">(.*?)</div>', html, re.S).group(1)
    groups = re.findall(r"<li><b>([^<]+)</b><ul>(.*?)</ul></li>", block, re.S)
    assert [g for g, _ in groups][-1] == "no drawing given"
    expected = {"LS-2040": [n for n in changed if n[-3:-1] == "56" and n != "eps56x"]}
    expected["LS-2041"] = [n for n in changed if n == "eps56x"]
    expected["no drawing given"] = [n for n in changed if n[-3:-1] != "56"]
    expected = {k: v for k, v in expected.items() if v}
    assert [g for g, _ in groups] == sorted(expected, key=lambda g: (g == "no drawing given", g))
    for drawing, items in groups:
        rows = re.findall(r"<li>(.*?)</li>", items, re.S)
        names = [re.match(r"(\w+)", r).group(1) for r in rows]
        assert names == expected[drawing]
        for name, row in zip(names, rows, strict=True):
            text = re.sub(r"<[^>]+>", "", row).replace("±", "+-").replace("&rarr;", "->")
            kind = "tighter" if proposed[name] < drawn[name] else "looser"
            unit = "arcsec" if name.startswith("eps") else "um"
            band = f"+-{drawn[name]:g} -> +-{proposed[name]:g} {unit}"
            assert band in text and kind in text, text
    assert "eps56x, mounting face flatness" in block or "eps56x" not in changed


def test_an_asymmetric_band_is_changed_as_the_revision_draws_it(tmp_path):
    """A band off centre is listed by its limits, the ones the next revision writes (it
    was listed as +-t, centred, and the drawing's nominal would have moved); a mean shift
    is shown in the tolerances table."""
    from tolalloc.study.revisions import revision_text

    text = described_text()
    edits = [
        ("delta15x = 20", "delta15x = [-10, 30]"),
        ("delta56y = 20", "delta56y = [-30, 10]"),
        ("delta15z = 20", "delta15z = { band = 20, shift_fraction = 0.25 }"),
    ]
    for old, new in edits:
        assert f"\n{old}\n" in text, old
        text = text.replace(f"\n{old}\n", f"\n{new}\n")
    path = tmp_path / "line_scan_paper.toml"
    path.write_text(text)
    review = run_review(tolalloc.load_study(path), samples=2048, sobol_samples=64, seed=2)
    html = review.to_html()
    written = tomllib.loads(revision_text(review.allocation, tmp_path / "b.toml", "B"))
    block = re.search(r'id="change-list">(.*?)</div>', html, re.S)[1]
    found = re.findall(r"<li>(\w+)(?:, [^:<]+)?: ([^<]*?) &rarr; ([^<]*?) (?:um|arcsec), ", block)
    listed = {name: (old, new) for name, old, new in found}
    shifted = [n for n in ("delta15x", "delta56y") if n in listed]
    assert shifted, block  # at least one of them changes
    for name in shifted:
        old_lo, old_hi = {"delta15x": (-10, 30), "delta56y": (-30, 10)}[name]
        band = written["tolerances"][name]
        lo, hi = band["band"] if isinstance(band, dict) else band
        assert listed[name] == (f"{old_lo:g} to {old_hi:g}", f"{lo:.6g} to {hi:.6g}")
        assert lo + hi == pytest.approx(old_lo + old_hi)  # the centre kept
    for name, (old, new) in listed.items():
        if name not in shifted:
            assert old.startswith("±") and new.startswith("±"), (name, old, new)
    tol = {r[0]: r for r in _rows(html, "tolerance-table")}
    assert tol["delta15z"][1] == "+-20, mean shift +5"
    assert tol["delta15x"][1] == "-10 to 30"


def test_the_costs_side_by_side_and_the_capped_sources(described):
    review, html = described
    a = review.allocation
    rows = _rows(html, "allocation-costs")
    assert len(rows) == 1
    heads = re.search(r'id="allocation-costs">\s*<thead>(.*?)</thead>', html, re.S).group(1)
    assert "study cost units" in heads
    cells = dict(zip(re.findall(r"<th[^>]*>([^<]*)</th>", heads)[1:], rows[0][1:], strict=True))
    # Each cost from the study's cost models by hand: reciprocal B / T, Spotts B / T^2.
    doc = tomllib.loads(described_text())["tolerances"]

    def cost(bands):
        total = 0.0
        for name, v in doc.items():
            spotts = isinstance(v, dict) and v.get("cost", {}).get("model") == "spotts"
            t = bands[name]
            total += 400.0 / t**2 if spotts else 10.0 / t
        return total

    drawn = {n: (v["band"] if isinstance(v, dict) else v) for n, v in doc.items()}
    assert float(cells["current bands"]) == pytest.approx(cost(drawn), rel=1e-3)
    assert float(cells["proposed"].split()[0]) == pytest.approx(cost(a.tolerances), rel=1e-3)
    if hasattr(a, "rounded") and a.rounded:
        assert float(cells["rounded to the drawing step"].split()[0]) == pytest.approx(
            cost(drawn | a.rounded), rel=1e-3
        )
    if getattr(a, "continuous", None):
        assert float(cells["continuous optimum"]) == pytest.approx(
            cost(drawn | a.continuous), rel=1e-3
        )
    for name in getattr(a, "capped", ()):
        assert re.search(rf"general-tolerance cap[^<]*\b{name}\b", html), name


def test_band_yield_figure_is_in_drawing_and_cost_units(described):
    review, html = described
    page = Outline(html)
    assert page.ids.get("fig-band-yield") == "figure"
    df = review.band_yield
    assert df.name.nunique() == 4
    # One sample: the review's first machines (2048 here), so at the drawn band each
    # curve is the plain Monte Carlo of those machines.
    base = tolalloc.simulate(review.study, 2048, seed=2).yield_
    assert np.allclose(df[df.factor == 1.0]["yield"], base)
    fig = report_html.band_yield_figure(review)
    panels = [ax for ax in fig.axes if ax.get_visible() and ax.get_ylabel().startswith("yield")]
    assert len(panels) == 4
    twins = [ax for ax in fig.axes if "study cost units" in ax.get_ylabel()]
    assert len(twins) == 4
    for ax, twin in zip(panels, twins, strict=True):
        name = re.match(r"half-band of (\w+) \[(\w+)\]", ax.get_xlabel()).group(1)
        unit = "arcsec" if name.startswith("eps") else "um"
        assert ax.get_xlabel() == f"half-band of {name} [{unit}]"
        part = df[df.name == name]
        t, c = twin.get_lines()[0].get_data()
        assert np.allclose(t, part.band)
        spotts = name[-3:-1] in ("15", "56") and name.startswith("eps")
        assert np.allclose(c, 400.0 / t**2 if spotts else 10.0 / t)


def test_band_yield_plot_without_cost_has_no_cost_axis():
    import pandas as pd

    df = pd.DataFrame(
        {
            "name": ["a"] * 3,
            "factor": [0.5, 1.0, 2.0],
            "band": [5.0, 10.0, 20.0],
            "unit": ["um"] * 3,
            "yield": [0.99, 0.95, 0.8],
            "yield_low": [0.98, 0.94, 0.78],
            "yield_high": [0.995, 0.96, 0.82],
        }
    )
    fig = plots.plot_band_yield(df, 0.9)
    assert [ax.get_xlabel() for ax in fig.axes] == ["half-band of a [um]"]


def test_a_calibrated_study_gets_no_band_yield_figure(tmp_path):
    # yield_against_band models the raw errors: against a calibrated budget it would
    # understate the yield, so the report says why there is no figure.
    calibrated = PAPER.with_name("line_scan_paper_calibrated.toml")
    text = calibrated.read_text().replace("enabled = true", "enabled = false")
    path = tmp_path / calibrated.name
    path.write_text(text)
    review = run_review(tolalloc.load_study(path), samples=1024, sobol_samples=64)
    html = review.to_html()
    assert review.band_yield is None and "band yield" not in review.timing
    assert "fig-band-yield" not in Outline(html).ids
    assert "not drawn for a calibrated study" in html


def test_labels_of_terms_and_of_sources_removed_since_the_parent(write_study, paper_text):
    """The calibration tables name profile terms (``delta23sx sin``) and the revision's
    diff names sources the child no longer has: both still get their drawing."""
    text = re.sub(
        r"^delta12x = .*$",
        'delta12x = { band = 10, description = "carriage seat", drawing = "LS-1002" }',
        paper_text,
        flags=re.M,
    )
    parent = tolalloc.load_study(write_study(text, "parent.toml"))
    child = tolalloc.load_study(write_study(paper_text, "child.toml"))
    assert report_html.label_of(parent, None, "delta12x") == "carriage seat, LS-1002"
    assert report_html.label_of(parent, None, "delta12x sin") == "carriage seat, LS-1002"
    assert report_html.label_of(child, None, "delta12x") == ""
    assert report_html.label_of(child, parent, "delta12x") == ""  # the child's own words win
    gone = replace_tolerances(child, "delta12x")
    assert report_html.label_of(gone, parent, "delta12x") == "carriage seat, LS-1002"
    assert report_html.label_of(gone, None, "nothing") == ""


def replace_tolerances(study, name):
    """``study`` without a tolerance for ``name`` (as a child that dropped the source)."""
    from dataclasses import replace

    return replace(study, tolerances={k: v for k, v in study.tolerances.items() if k != name})
