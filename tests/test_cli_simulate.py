"""`simulate` on the command line and in the API, against closed forms.

The oracle is a study whose image error is known exactly: the carriage's
constant x offset ``delta23sx`` moves every image point by exactly that offset
along the scan (tests/test_cli_core.py checks the model does), so with
``delta23sx ~ U(-b, b)`` the worst |x error| over the field is ``|delta| / pitch``,
uniform on ``[0, A]`` with ``A = b / pitch``, and the y error is zero. Yield,
quantiles, spread, Cpk and the worst-case stack follow in closed form (scipy's
uniform distribution gives the quantiles).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

import tolalloc
from tolalloc.analysis.montecarlo import BLOCK_SIZE
from tolalloc.analysis.results import SimulationResult

BAND_UM = 5.0
PITCH_MM = 0.0304  # the paper study's scan pitch
A_PX = BAND_UM * 1e-3 / PITCH_MM  # the largest |x error|, px
BUDGET_X = 0.1
N = 20_000


@pytest.fixture
def linear(with_tolerances):
    return with_tolerances(
        f'delta23sx = {{ band = {BAND_UM}, distribution = "uniform" }}\n',
        replace=[("x_px = 2.0", f"x_px = {BUDGET_X}")],
    )


def worst_abs():
    """|x error| over the field: uniform on [0, A]."""
    return stats.uniform(0.0, A_PX)


def binomial_sd(p, n=N):
    return np.sqrt(p * (1 - p) / n)


def test_simulate_json_against_the_closed_form(cli, linear):
    result = cli("simulate", linear.path, "--samples", str(N), "--seed", "4", "--json")
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert out["samples"] == N and out["seed"] == 4 and out["auto"] is False
    p = BUDGET_X / A_PX  # P(|delta| / pitch <= budget)
    assert out["yield"] == pytest.approx(p, abs=4 * binomial_sd(p))
    assert out["ppm_out"] == pytest.approx(1e6 * (1 - out["yield"]), rel=1e-12)
    lo, hi = out["yield_ci"]
    assert hi - lo == pytest.approx(2 * 1.96 * binomial_sd(p), rel=0.05)
    truth = worst_abs()
    for key, q in (("p50", 0.5), ("p95", 0.95), ("p99", 0.99), ("p99_73", 0.9973)):
        # sampling error of a quantile of a uniform: sqrt(q (1 - q) / n) of the range
        assert out["x"][key] == pytest.approx(truth.ppf(q), abs=5 * A_PX * binomial_sd(q)), key
    assert out["x"]["p99_73"] < out["x"]["max"] <= A_PX * (1 + 1e-9)
    assert out["x"]["wc_px"] == pytest.approx(A_PX, rel=1e-6)  # first order is exact here
    assert out["x"]["budget_px"] == BUDGET_X
    for key in ("p50", "p99_73", "max", "wc_px", "rss_px", "bender_px"):
        assert out["y"][key] == pytest.approx(0.0, abs=1e-12), key
    assert out["y"]["cpk"] is None  # no spread in y: Cpk is undefined, not infinite


def test_distortion_field_and_cpk_against_the_closed_form(linear):
    r = tolalloc.simulate(linear, N, seed=1)
    field = r.field_to_pandas()
    assert list(field.columns) == ["x_mm", "y_mm", "mean_x_px", "std_x_px", "mean_y_px", "std_y_px"]
    np.testing.assert_array_equal(field[["x_mm", "y_mm"]].to_numpy(), linear.field_mm)
    sigma = stats.uniform(-A_PX, 2 * A_PX).std()  # A / sqrt(3)
    # every point moves together: the same spread everywhere, no mean
    np.testing.assert_allclose(field.std_x_px, sigma, rtol=0.02)
    np.testing.assert_allclose(field.mean_x_px, 0.0, atol=4 * sigma / np.sqrt(N))
    np.testing.assert_allclose(field[["mean_y_px", "std_y_px"]], 0.0, atol=1e-12)
    worst_mean = np.abs(field.mean_x_px).max()
    assert r.cpk["x"] == pytest.approx((BUDGET_X - worst_mean) / (3 * sigma), rel=0.03)
    df = r.to_pandas()
    assert list(df.index) == ["x", "y"]
    assert df.loc["x", "budget_px"] == BUDGET_X and df.loc["x", "wc_px"] == pytest.approx(A_PX)


def test_an_asymmetric_band_moves_the_mean_and_cpk(with_tolerances):
    """Uniform on [-2, 8] um: mean 3 um, Cpk (budget - |mean|) / (3 sigma) in closed form."""
    lo_um, hi_um, budget = -2.0, 8.0, 0.2
    study = with_tolerances(
        f'delta23sx = {{ band = [{lo_um}, {hi_um}], distribution = "uniform" }}\n',
        replace=[("x_px = 2.0", f"x_px = {budget}")],
    )
    r = tolalloc.simulate(study, N, seed=2)
    x = stats.uniform(lo_um * 1e-3 / PITCH_MM, (hi_um - lo_um) * 1e-3 / PITCH_MM)  # px
    np.testing.assert_allclose(r.mean_px[:, 0], x.mean(), atol=4 * x.std() / np.sqrt(N))
    np.testing.assert_allclose(r.std_px[:, 0], x.std(), rtol=0.02)
    assert r.cpk["x"] == pytest.approx((budget - x.mean()) / (3 * x.std()), rel=0.03)
    p = x.cdf(budget) - x.cdf(-budget)
    assert r.yield_ == pytest.approx(p, abs=4 * binomial_sd(p))


def test_simulate_terminal_summary_shows_the_numbers(cli, linear):
    result = cli("simulate", linear.path, "--samples", str(N), "--seed", "4")
    assert result.exit_code == 0, result.output
    shown = float(re.search(r"yield ([0-9.]+) %", result.output).group(1)) / 100
    p = BUDGET_X / A_PX
    assert shown == pytest.approx(p, abs=4 * binomial_sd(p))
    assert "p99.73" in result.output and "x [px]" in result.output
    wc_row = next(line for line in result.output.splitlines() if "WC stack" in line)
    assert f"{A_PX:.3f}" in wc_row


def test_the_plot_has_histograms_and_field_maps(linear):
    fig = tolalloc.simulate(linear, 2048, seed=1).plot()
    assert len(fig.axes) >= 4


def test_a_result_holds_the_stacks_it_is_given(linear):
    """The analysis computes the stacks; the result object only holds them."""
    real = tolalloc.simulate(linear, 64, seed=0)
    given = {"wc_px": [7.0, 8.0], "rss_px": [5.0, 6.0], "bender_px": [7.5, 9.0]}
    stats_ = type("Stats", (), {})()
    stats_.n, stats_.within, stats_.hist, stats_.max = real.samples, real.within, real.hist, [1, 1]
    stats_.moments = type("M", (), {"mean": real.mean_px, "std": real.std_px})()
    stats_.lengths = None  # no measured lengths in this study
    held = SimulationResult(linear, 0, stats_, given)
    assert held.direction("x")["wc_px"] == 7.0 and held.direction("y")["bender_px"] == 9.0


def test_defaults_are_the_documented_ones(linear):
    r = tolalloc.simulate(linear)
    assert r.samples == 10_000 and r.seed == 0 and r.auto is False


def test_auto_stops_when_converged(linear):
    """All machines within a loose budget: the first doubling already converges."""
    from tolalloc.analysis.montecarlo import AUTO

    loose = replace(linear, budget=replace(linear.budget, x_px=1.0))  # A = 0.164 px
    r = tolalloc.simulate(loose, "auto", seed=3)
    assert r.auto is True and r.samples == 2 * AUTO["start"] and r.yield_ == 1.0
    assert r.quantiles["x"]["p99_73"] == pytest.approx(worst_abs().ppf(0.9973), rel=0.01)


def test_progress_is_a_callback(linear):
    calls = []
    n = 2 * BLOCK_SIZE + 100
    tolalloc.simulate(linear, n, seed=0, workers=1, progress=lambda *a: calls.append(a))
    assert calls == [(BLOCK_SIZE, n), (2 * BLOCK_SIZE, n), (n, n)]


def test_the_engine_draws_no_terminal():
    code = "import sys, tolalloc.analysis.montecarlo; print('rich' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_direction_without_error_reports_a_worst_of_plus_zero(cli, with_tolerances):
    """Errors in x only: y's worst |error| is 0, not the -0.0 it was printed as."""
    import math

    study = with_tolerances("delta12x = 10\n")
    r = cli("simulate", study.path, "--samples", 2048, "--json")
    assert r.exit_code == 0, r.output
    worst = json.loads(r.stdout)["y"]["max"]
    assert worst == 0.0 and math.copysign(1.0, worst) == 1.0
