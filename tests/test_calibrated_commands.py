"""The calibration wired into the loader and the commands (issue 12).

The core (fit, first order, exact path) is tested in test_calibration.py; here
each command is checked against an oracle built another way: errors a model can
represent exactly, lengths a translation cannot change, the first-order variance
of :class:`~tolalloc.analysis.calibration.FirstOrder` against the Monte Carlo
and the allocation surrogate, and bit-identity with the raw path.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import tolalloc
from tolalloc.analysis import calibration as C
from tolalloc.analysis.montecarlo import simulate
from tolalloc.errors import StudyError

ROOT = Path(__file__).resolve().parents[1]
CALIBRATED = ROOT / "studies" / "line_scan_paper_calibrated.toml"
AFFINE = '\n[calibration]\nmodel = "affine"\n'
SPAN = '\n[[measurand]]\nname = "span"\npoints = [[-90.0, -45.0], [92.5, 60.0]]\n'


@pytest.fixture(scope="module")
def calibrated():
    return tolalloc.load_study(CALIBRATED)


@pytest.fixture
def study_text(paper_text, write_study):
    """The paper study with only ``tolerances``, ``k1 = 0`` and extra top-level tables."""

    def make(tolerances, extra="", k1_zero=True, budget=None, name="s.toml"):
        text = paper_text.split("[tolerances]")[0]
        if k1_zero:
            text = text.replace("k1 = 8.64e-3", "k1 = 0.0")
        if budget is not None:
            text = text.replace("x_px = 2.0\ny_px = 2.0\n", budget)
        return write_study(text + extra + "\n[tolerances]\n" + tolerances, name)

    return make


# ---------------------------------------------------------------- loader


def test_study_without_calibration_is_raw(paper):
    assert paper.calibration.model == "none"
    assert not C.is_calibrated(paper.calibration)
    assert paper.budget.length_um == float("inf")


def test_calibrated_study_loads(calibrated):
    cal = calibrated.calibration
    assert cal.model == "affine" and len(cal.target_mm) == 400 and len(cal.measurands) == 3
    assert calibrated.with_bands({"delta12x": 5.0}).calibration is cal
    poly = calibrated.with_calibration("polynomial", 2).calibration
    assert (poly.model, poly.degree) == ("polynomial", 2)
    assert poly.target_mm is cal.target_mm


def test_length_budget_alone(study_text):
    path = study_text("delta12x = 10\n", SPAN, budget="length_um = 3.0\n")
    s = tolalloc.load_study(path)
    assert s.budget.length_um == 3.0
    assert np.isinf(s.budget.x_px) and np.isinf(s.budget.y_px)


@pytest.mark.parametrize(
    ("extra", "budget", "key"),
    [
        ("", "x_px = 2.0\ny_px = 2.0\nlength_um = 3.0\n", "[budget] length_um"),
        ("", "x_px = 2.0\n", "[budget] y_px"),
        (
            AFFINE + "target = { points = [[-200, 0], [200, 0], [0, 50], [10, -50]] }\n",
            None,
            "[calibration] target",
        ),
        ('\n[[measurand]]\nname = "far"\npoints = [[0, 0], [400, 0]]\n', None, "[[measurand]]"),
    ],
)
def test_bad_calibration_geometry_and_budget(study_text, extra, budget, key):
    with pytest.raises(StudyError) as exc:
        tolalloc.load_study(study_text("delta12x = 10\n", extra, budget=budget))
    assert key in str(exc.value)


# ---------------------------------------------------------------- simulate


def test_affine_representable_errors_leave_no_residual(study_text):
    # With k1 = 0 object translations move the image by an offset (x, y) and
    # a y scale (z): affine functions of the position, which affine removes.
    tol = "delta34x = 10\ndelta34y = 10\ndelta34z = 10\n"
    s = tolalloc.load_study(study_text(tol, AFFINE + SPAN))
    cal = simulate(s, 2048, seed=3)
    raw = simulate(s.with_calibration("none"), 2048, seed=3)
    assert cal.yield_ == 1.0
    assert max(cal.quantiles[d]["max"] for d in "xy") < 1e-9
    assert min(raw.quantiles[d]["max"] for d in "xy") > 0.1
    assert cal.length_quantiles["max"] < 1e-6  # um
    assert raw.length_quantiles["max"] > 0.1  # z: a scale error
    for r in (cal, raw):
        assert set(r.to_dict()) >= {"calibration", "lengths"}


def test_translation_changes_no_length(study_text):
    s = tolalloc.load_study(study_text("delta34x = 10\ndelta34y = 10\n", SPAN, k1_zero=False))
    r = simulate(s, 2048, seed=3)
    assert r.study.calibration.model == "none" and r.quantiles["x"]["max"] > 0.3
    assert r.length_quantiles["max"] < 1e-6  # um


def test_none_reproduces_the_raw_numbers_bit_for_bit(paper):
    a = simulate(paper, 3000, seed=5).to_dict()
    b = simulate(paper.with_calibration("none"), 3000, seed=5).to_dict()
    assert a == b
    assert "calibration" not in a


def test_measurands_alone_leave_the_image_stacks_raw(paper, write_study):
    """A [[measurand]] (or --calibration none on a calibrated study) fits nothing: the image
    stacks are the raw study's, bit for bit. They once came from the profile-term expansion
    of the calibrated path (worst case 7.1682 against 7.1637 px)."""
    from tolalloc.analysis.montecarlo import _first_order

    raw = _first_order(paper)
    measured = tolalloc.load_study(write_study(paper.path.read_text() + SPAN, "m.toml"))
    assert C.is_calibrated(measured.calibration) and len(measured.calibration.measurands) == 1
    got = _first_order(measured)
    for key in ("wc_px", "rss_px", "bender_px"):
        np.testing.assert_array_equal(got[key], raw[key])
    assert got["length_rss_um"].shape == (1,) and got["length_rss_um"][0] > 0
    # a fitted model keeps the calibrated path's stacks: the residual's, well below raw
    from tolalloc.analysis.stacks import calibrated_stacks

    fitted = measured.with_calibration("affine")
    residual = _first_order(fitted)
    np.testing.assert_array_equal(
        residual["rss_px"], calibrated_stacks(fitted)["rss_px"].max(axis=1)
    )
    assert np.all(residual["rss_px"] < raw["rss_px"])


def test_calibrated_spread_matches_the_first_order(calibrated):
    # The exact-model Monte Carlo residual against the projected first-order
    # variance (bands, profile terms, target noise), point by point.
    r = simulate(calibrated, 8192, seed=1)
    fo = C.first_order(calibrated, calibrated.calibration)
    predicted = C.to_pixels(calibrated, np.sqrt(fo.variance())).T  # (m, 2)
    assert np.allclose(r.std_px, predicted, rtol=0.06)
    raw = simulate(calibrated.with_calibration("none"), 8192, seed=1)
    assert raw.yield_ < 0.95 < r.yield_
    assert r.quantiles["x"]["p99_73"] < 0.1 * raw.quantiles["x"]["p99_73"]
    # Lengths: the exact change's spread against u . (e2 - e1) of the first order at
    # the ends (bands, and the target noise's covariance taken through the same map),
    # and the worst of the three at least as large as the widest one's typical value.
    cal = calibrated.calibration
    fit = C.Correction(cal, calibrated.model, cal.measurand_points)
    ends = C.first_order(calibrated, cal, correction=fit)
    L = C.length_columns(cal, fit.judged, ends.R)  # (k, K), mm per drawing unit
    n = len(fit.judged.points)
    N = C.length_columns(cal, fit.judged, ends.noise.reshape(2, n, 2 * n))  # (k, 2 n)
    N = C.length_columns(cal, fit.judged, N.T.reshape(2, n, -1))  # (k, k), mm^2
    var = np.einsum("kc,cd,kd->k", L, ends.columns.cov, L) + np.diag(N)
    predicted_um = 1e3 * np.sqrt(var)
    assert np.allclose(r.lengths.std, predicted_um, rtol=0.05)
    assert r.length_quantiles["p50"] > 0.5 * r.lengths.std.max()


def test_length_budget_decides_the_yield(study_text):
    tol = "delta34x = 10\ndelta15z = 20\n"  # the camera's height scales lengths
    budget = "length_um = {}\n"
    strict = tolalloc.load_study(study_text(tol, SPAN, budget=budget.format(1e-6)))
    loose = tolalloc.load_study(study_text(tol, SPAN, budget=budget.format(1e6), name="b.toml"))
    assert simulate(strict, 2048, seed=0).yield_ < 0.01
    assert simulate(loose, 2048, seed=0).yield_ == 1.0


def test_calibrated_simulate_does_not_depend_on_blocks(calibrated):
    from tolalloc.analysis.backends import LocalBackend

    a = simulate(calibrated, 5000, seed=2, backend=LocalBackend(1)).to_dict()
    b = simulate(calibrated, 5000, seed=2, backend=LocalBackend(2)).to_dict()
    assert a == b


# ---------------------------------------------------------------- allocate, sobol


def test_calibrated_surrogate_is_the_first_order_variance(calibrated):
    from tolalloc.analysis.surrogate import Stackup

    st = Stackup.of(calibrated, "rss", 3.0)
    fo = C.first_order(calibrated, calibrated.calibration)
    expected = C.to_pixels(calibrated, 3.0 * np.sqrt(fo.variance()) + np.abs(fo.offset))
    assert np.allclose(st.stack(st.current), expected.reshape(-1), rtol=1e-10, atol=1e-12)
    # The simulate stacks: Bender is the RSS spread inflated 1.5 times, about the same shift.
    from tolalloc.analysis.stacks import calibrated_stacks

    stacks = calibrated_stacks(calibrated)
    shift = np.abs(C.to_pixels(calibrated, fo.offset))
    assert np.allclose(stacks["bender_px"] - shift, 1.5 * (stacks["rss_px"] - shift))
    raw = Stackup.of(calibrated.with_calibration("none"), "rss", 3.0)
    assert raw.stack(raw.current).max() > 10 * st.stack(st.current).max()


def test_sobol_outputs_are_the_calibrated_residual(study_text):
    from tolalloc.analysis.ranking import model_task

    s = tolalloc.load_study(study_text("delta34x = 10\ndelta34y = 10\n", AFFINE + SPAN))
    u = np.random.default_rng(0).random((64, 2))
    calibrated, raw = model_task(s, None, u), model_task(s.with_calibration("none"), None, u)
    assert calibrated.shape == raw.shape == (3, 64)
    assert np.abs(calibrated).max() < 1e-9
    assert raw[0].min() > 0 and raw[2].min() > 0


# ---------------------------------------------------------------- CLI


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ("bogus", "expected one of"),
        ("polynomial", "polynomial:DEGREE"),
        ("polynomial:1", "DEGREE 2 to 8"),
        ("affine:2", "only polynomial takes a degree"),
        ("polynomial:9", "DEGREE 2 to 8"),  # as a study file's degree (it once took 10)
    ],
)
@pytest.mark.parametrize(
    "command", ["simulate", "sensitivity", "sobol", "allocate", "review", "evaluate"]
)
def test_bad_calibration_flag(cli, tmp_path, command, value, words):
    out = tmp_path / "r.html"
    errors = tmp_path / "errors.csv"
    errors.write_text("delta12x\n5\n")
    extra = {"review": ("-o", out), "evaluate": ("--errors", errors)}.get(command, ())
    r = cli(command, ROOT / "studies" / "line_scan_paper.toml", "--calibration", value, *extra)
    assert r.exit_code == 2, r.output
    assert "--calibration" in r.output and words in r.output
    assert "Traceback" not in r.output
    assert not out.exists()


def test_cli_none_is_the_raw_simulation(cli):
    paper = ROOT / "studies" / "line_scan_paper.toml"
    a = cli("simulate", paper, "--samples", "2048", "--json")
    b = cli("simulate", paper, "--samples", "2048", "--json", "--calibration", "none")
    assert a.exit_code == b.exit_code == 0
    assert json.loads(a.stdout) == json.loads(b.stdout)
    c = cli("simulate", paper, "--samples", "2048", "--json", "--calibration", "affine")
    cal = json.loads(c.stdout)
    assert cal["calibration"] == "affine"
    assert cal["x"]["p99_73"] < 0.5 * json.loads(a.stdout)["x"]["p99_73"]


def test_sensitivity_records_what_calibration_removes(cli, calibrated):
    r = cli("sensitivity", CALIBRATED, "--json")
    assert r.exit_code == 0, r.output
    rec = {(x["name"], x["direction"]): x for x in json.loads(r.stdout)}
    # A base translation is an offset in x: affine removes all of it.
    assert rec["delta12x", "x"]["removed_pct"] == pytest.approx(100.0, abs=1e-6)
    assert rec["delta12x", "x"]["raw_max_px"] == pytest.approx(rec["delta12x", "x"]["max_abs_px"])
    # The 10 mm lead error resolved by the 2.5 mm target pitch stays.
    terms = {t["term"]: t for t in rec["delta23sx", "x"]["terms"]}
    assert set(terms) == {"sin", "cos"}
    assert abs(terms["cos"]["removed_pct"]) < 5
    # Raw: today's records, and what the calibrated ones call raw.
    raw = json.loads(cli("sensitivity", CALIBRATED, "--json", "--calibration", "none").stdout)
    assert all("removed_pct" not in x for x in raw)
    for x in raw:
        assert rec[x["name"], x["direction"]]["raw_max_px"] == pytest.approx(x["max_abs_px"])


def test_sensitivity_of_a_calibrated_study_with_sources_left_unbanded(cli, study_text):
    """Sources without a band have sensitivities but no calibration column: the table shows
    '-' and the JSON null for what calibration removes (it once raised a KeyError)."""
    path = study_text("delta12x = 10\neps56x = 5\n", AFFINE)
    r = cli("sensitivity", path, "--json")
    assert r.exit_code == 0, r.output
    rec = {(x["name"], x["direction"]): x for x in json.loads(r.stdout)}
    assert rec["delta12x", "x"]["removed_pct"] == pytest.approx(100.0, abs=1e-6)  # an offset
    unbanded = rec["delta23y", "y"]
    assert unbanded["max_abs_px"] > 0 and unbanded["removed_pct"] is None
    assert unbanded["terms"] == []
    table = cli("sensitivity", path)
    assert table.exit_code == 0, table.output
    assert "delta23y" in table.output and "without a band" in table.output


def test_sensitivity_shows_error_a_coupled_fit_adds_where_there_was_none(cli, paper):
    """A rigid fit turns the image about z to take out x errors, so the z turns (eps..z),
    which move the paper's image in x only, get a y sensitivity; the table once left them
    out (it kept rows with a raw sensitivity) and the JSON called them 0 % removed."""
    import re

    paper = paper.path

    r = cli("sensitivity", paper, "--calibration", "rigid", "--json")
    assert r.exit_code == 0, r.output
    rec = {(x["name"], x["direction"]): x for x in json.loads(r.stdout)}
    for name in ("eps12z", "eps23z", "eps15z", "eps56z"):
        y = rec[name, "y"]
        assert y["raw_max_px"] == 0 and y["max_abs_px"] == 0
        assert y["calibrated_max_px"] > 1e-3 and y["removed_pct"] is None
    assert rec["delta12y", "y"]["removed_pct"] == pytest.approx(100.0, abs=1e-6)  # an offset
    text = cli("sensitivity", paper, "--calibration", "rigid").output
    y_part = text.split("image y sensitivities")[1]
    for name in ("eps12z", "eps15z"):
        row = re.search(rf"{name}\b.*", y_part)[0]
        assert row.rstrip(" │").endswith("added"), row


# ---------------------------------------------------------------- review


def test_review_says_what_calibration_buys(calibrated):
    from tolalloc.report.review import run_review

    s = replace(calibrated, allocation=replace(calibrated.allocation, enabled=False))
    review = run_review(s, samples=4096, sobol_samples=64, seed=0)
    buys = review.calibration_buys()
    assert buys["yield"]["raw"] < 0.95 and buys["yield"]["calibrated"] == 1.0
    assert "delta23sx" in [b[0] for b in buys["binds"]]
    harmless = [h[0] for h in buys["harmless"]]
    assert {"eps56y", "delta12x"} <= set(harmless) and "delta23sx" not in harmless
    html = review.to_html()
    assert "What calibration buys" in html and "Calibration: affine." in html
    assert 'id="binds-table"' in html and 'id="fig-raw-simulation"' in html
    assert review.to_dict()["calibration_buys"]["binds"][0] == "delta23sx"


def test_a_source_s_drift_does_not_make_its_band_bind(write_study):
    """eps15x's +-20 arcsec band is removed by the affine fit (0.063 px left, under 5 % of
    the 2 px budget) while its 5 arcsec drift, never fitted, is 0.39 px: the drift column
    once counted as the band's and listed eps15x as still binding."""
    from tolalloc.report.review import run_review

    text = CALIBRATED.read_text().replace(
        'model = "affine"\n', 'model = "affine"\ndrift = { eps15x = 5 }\n', 1
    )
    study = tolalloc.load_study(write_study(text, "drift.toml"))
    assert "eps15x" in study.calibration.drift
    s = replace(study, allocation=replace(study.allocation, enabled=False))
    buys = run_review(s, samples=2048, sobol_samples=64, seed=0).calibration_buys()
    binds = {b[0] for b in buys["binds"]}
    harmless = {h[0]: h for h in buys["harmless"]}
    assert "eps15x" not in binds and "eps15x" in harmless
    assert harmless["eps15x"][2] < 0.05 * 2.0 < harmless["eps15x"][1]  # calibrated, raw px


def test_calibration_costs_raw_against_calibrated(study_text):
    """Sources affine calibration removes entirely: calibrated, nothing limits the bands
    but their upper bounds; raw, the 0.5 px budget does."""
    from tolalloc.analysis.surrogate import Stackup
    from tolalloc.report.review import COST_CHECK_SAMPLES, calibration_costs

    tol = "delta34x = 10\ndelta34y = 10\ndelta34z = 10\n"
    s = tolalloc.load_study(study_text(tol, AFFINE, budget="x_px = 0.5\ny_px = 0.5\n"))
    costs = calibration_costs(s, None, seed=0)
    stack = Stackup.of(s, "rss", 3.0)
    loosest = s.cost(dict(zip(stack.free, stack.upper, strict=True)))
    assert costs["calibrated"]["first_order"] == pytest.approx(loosest, rel=1e-6)
    assert costs["calibrated"]["allocated"] is None and costs["calibrated"]["status"] is None
    # Raw, the bands must tighten: dearer than the loosest (reciprocal costs).
    raw = costs["raw"]
    assert raw["first_order"] > 1.05 * loosest
    assert raw["samples"] == COST_CHECK_SAMPLES and 0.0 < raw["yield"] <= 1.0
    lo, hi = raw["yield_ci"]
    assert lo <= raw["yield"] <= hi
    assert costs["current"] == pytest.approx(s.cost()) and costs["budget_px"] == [0.5, 0.5]


def test_review_prices_the_calibration(study_text):
    """The review's allocation beside the raw first-order optimum, in the JSON and the HTML."""
    from tolalloc.report.review import run_review

    tol = "delta34x = 10\ndelta34y = 10\ndelta34z = 10\neps56x = 5\n"
    s = tolalloc.load_study(study_text(tol, AFFINE, budget="x_px = 0.5\ny_px = 0.5\n"))
    review = run_review(s, samples=2048, sobol_samples=64, seed=0)
    cost = review.calibration_buys()["cost"]
    assert cost["calibrated"]["allocated"] == pytest.approx(review.allocation.cost)
    assert cost["calibrated"]["status"] == review.allocation.status
    first = review.allocation.attempts[0]
    assert first.scale == 1.0 and cost["calibrated"]["first_order"] == pytest.approx(first.cost)
    assert review.to_dict()["calibration_buys"]["cost"] == cost
    html = review.to_html()
    assert 'id="calibration-cost-note"' in html and "first-order cost" in html
    assert "calibration costs" in review.timing


def test_raw_review_says_no_calibration(paper):
    from tolalloc.report.html import calibration_summary

    assert "No calibration" in calibration_summary(paper, "none")
