"""First-order stacks against hand-computed ones: measured rail tables point by
point, and the actual mean of a shifted distribution."""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy import stats

from tolalloc.analysis.stacks import stacks

ARCSEC = np.pi / 648000
PITCH = 0.0304  # scan pitch, object mm per x pixel


def paper_with(paper_text, write_study, line):
    import tolalloc

    name = line.split(" = ")[0]
    text = re.sub(rf"^{name} = .*$", line, paper_text, count=1, flags=re.M)
    assert line in text
    return tolalloc.load_study(write_study(text, f"{abs(hash(line))}.toml"))


@pytest.mark.parametrize("source", ["eps23sx", "eps23sz"])
def test_constant_table_stacks_like_the_same_value(paper_text, write_study, tmp_path, source):
    """A constant table of 7 arcsec is the value 7: the Monte Carlo cannot tell them
    apart, and neither may the first-order stacks (they were 27 % apart)."""
    (tmp_path / "seven.csv").write_text("position_mm,value\n-150,7\n150,7\n")
    table = paper_with(
        paper_text, write_study, f'{source} = {{ profile = "table", table = "seven.csv" }}'
    )
    value = paper_with(paper_text, write_study, f"{source} = {{ value = 7 }}")
    a, b = stacks(table), stacks(value)
    for key in ("wc_px", "rss_px", "bender_px"):
        np.testing.assert_allclose(a[key], b[key], rtol=1e-12, err_msg=key)
    without = paper_with(paper_text, write_study, f"{source} = {{ value = 0 }}")
    assert np.abs(a["wc_px"] - stacks(without)["wc_px"]).max() > 0.03


@pytest.mark.parametrize("points", [None, [[30.0, 40.0], [-70.0, -100.0], [95.0, 0.0]]])
def test_linear_ramp_table_against_hand_computed_stacks(with_tolerances, tmp_path, points):
    """delta23sx measured as e(q) = 2 + 0.05 q um, the point at x scanned at q = -x, on
    top of delta34x = -4 um: the mean shift is |e(-x) - 4| (all three at 1 mm/mm in x).
    Random parts: delta12x +-10 um (1 mm/mm) and eps15y +-20 arcsec (455 mm/rad)."""
    rows = "".join(f"{q},{2.0 + 0.05 * q}\n" for q in (-150.0, 30.0, 150.0))
    (tmp_path / "ramp.csv").write_text("position_mm,value\n" + rows)
    study = with_tolerances(
        'delta23sx = { profile = "table", table = "ramp.csv" }\n'
        "delta34x = { value = -4 }\ndelta12x = 10\neps15y = 20\n"
    )
    x = (study.field_mm if points is None else np.array(points))[:, 0]
    shift = np.abs(2.0 - 0.05 * x - 4.0) * 1e-3 / PITCH
    a1, a2 = 10e-3 / PITCH, 455.0 * 20 * ARCSEC / PITCH
    s = stacks(study, None if points is None else np.array(points))
    assert s["wc_px"].shape == (2, len(x))
    np.testing.assert_allclose(s["wc_px"][0], shift + a1 + a2, rtol=1e-9)
    np.testing.assert_allclose(s["rss_px"][0], shift + np.hypot(a1, a2), rtol=1e-9)
    np.testing.assert_allclose(s["bender_px"][0], shift + 1.5 * np.hypot(a1, a2), rtol=1e-9)


@pytest.mark.parametrize(
    "distribution, mean, reach",
    [
        ("normal", 9.5, 27.0),
        ("uniform", 9.5, 27.0),
        ("triangular", 9.5, 27.0),
        (
            "truncnormal",
            stats.truncnorm(-19.5 / 17.5 * 3, 15.5 / 17.5 * 3, 9.5, 17.5 / 3).mean(),
            25.0,
        ),
    ],
)
def test_stacks_take_the_actual_mean(at_points, distribution, mean, reach):
    """Band [-10, 25], shift +2, one point where d x / d delta12x = 1: RSS shifts by the
    actual mean; the worst case reaches the support's far end (a truncated normal's
    is the band's, 25; a moved process's is 27)."""
    body = f'delta12x = {{ band = [-10, 25], shift = 2, distribution = "{distribution}" }}\n'
    s = stacks(at_points(body))
    a = 1e-3 / PITCH
    assert s["wc_px"][0, 0] == pytest.approx(a * reach, rel=1e-9)
    assert s["rss_px"][0, 0] == pytest.approx(a * (mean + 17.5), rel=1e-9)
    assert s["bender_px"][0, 0] == pytest.approx(a * (mean + 1.5 * 17.5), rel=1e-9)
