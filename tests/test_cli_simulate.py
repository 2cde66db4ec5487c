from __future__ import annotations

import json

import numpy as np
import pytest

import tolalloc


def test_simulate_json_has_the_keys_and_matches_the_api(cli, paper):
    result = cli("simulate", paper.path, "--samples", "3000", "--seed", "4", "--json")
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert {"samples", "seed", "yield", "yield_ci", "ppm_out", "x", "y"} <= set(out)
    assert out["samples"] == 3000 and out["seed"] == 4
    for d in "xy":
        assert {"p50", "p95", "p99", "p99_73", "max", "wc_px", "rss_px"} <= set(out[d])
        q = out[d]
        assert q["p50"] <= q["p95"] <= q["p99"] <= q["p99_73"] <= q["max"]
    api = tolalloc.simulate(paper, 3000, seed=4)
    assert out["yield"] == api.yield_
    assert out["x"]["p99_73"] == api.quantiles["x"]["p99_73"]
    lo, hi = out["yield_ci"]
    assert lo <= out["yield"] <= hi


def test_simulate_terminal_summary(cli, paper):
    result = cli("simulate", paper.path, "--samples", "2000")
    assert result.exit_code == 0
    assert "yield" in result.output and "p99.73" in result.output and "x [px]" in result.output


def test_result_frames_and_plot(paper):
    r = tolalloc.simulate(paper, 2048, seed=1)
    df = r.to_pandas()
    assert list(df.index) == ["x", "y"]
    assert {"p99_73_px", "max_px", "wc_px", "rss_px", "bender_px", "cpk", "budget_px"} <= set(
        df.columns
    )
    field = r.field_to_pandas()
    assert list(field.columns) == ["x_mm", "y_mm", "mean_x_px", "std_x_px", "mean_y_px", "std_y_px"]
    assert len(field) == 121
    fig = r.plot()
    assert len(fig.axes) >= 4
    np.testing.assert_allclose(field.std_x_px, r.std_px[:, 0])


def test_cpk_is_the_field_minimum(paper):
    r = tolalloc.simulate(paper, 2048, seed=1)
    c = (2.0 - np.abs(r.mean_px)) / (3 * r.std_px)
    assert r.cpk["x"] == pytest.approx(c[:, 0].min())
    assert r.cpk["y"] == pytest.approx(c[:, 1].min())
