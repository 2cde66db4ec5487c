"""`sensitivity` and `evaluate` on the command line, checked against the API
and the model."""

from __future__ import annotations

import io
import json
import tomllib

import numpy as np
import pandas as pd
import pytest

import tolalloc


def test_sensitivity_json_keys_and_values(cli, paper):
    result = cli("sensitivity", paper.path, "--json")
    assert result.exit_code == 0
    records = json.loads(result.output)
    assert len(records) == 72
    assert set(records[0]) == {"name", "kind", "direction", "max_abs", "max_abs_px", "share_pct"}
    by = {(r["direction"], r["name"]): r for r in records}
    assert by[("x", "eps15y")]["share_pct"] == pytest.approx(30.95, abs=0.01)
    # Pixels per drawing unit: x via the 0.0304 mm scan pitch, y via the 0.007 mm pixel
    # pitch; um and arcsec (pi / 648000 rad) as drawn.
    eps = by[("x", "eps15y")]
    assert eps["max_abs_px"] == pytest.approx(eps["max_abs"] * np.pi / 648000 / 0.0304, rel=1e-9)
    lin = by[("y", "delta12y")]
    assert lin["max_abs_px"] == pytest.approx(lin["max_abs"] * 1e-3 / 0.007, rel=1e-9)
    assert eps["max_abs"] == pytest.approx(455, rel=2e-3)  # the paper's Table 2, mm/rad
    table = tolalloc.sensitivity_table(paper).set_index(["direction", "name"])
    assert table.loc[("x", "eps15y"), "max_abs_unit"] == "mm/rad"
    assert table.loc[("y", "delta12y"), "max_abs_unit"] == "mm/mm"
    assert table.loc[("x", "eps15y"), "px_unit"] == "px/arcsec"
    assert by[("x", "eps15y")]["kind"] == "angular"
    assert by[("y", "delta12y")]["kind"] == "linear"
    for kind in ("linear", "angular"):
        for d in "xy":
            total = sum(
                r["share_pct"] for r in records if r["kind"] == kind and r["direction"] == d
            )
            assert total == pytest.approx(100.0)


def test_sensitivity_table_on_terminal(cli, paper):
    result = cli("sensitivity", paper.path)
    assert result.exit_code == 0
    assert "eps15y" in result.output and "31.0" in result.output and "37.6" in result.output


def test_evaluate_csv_and_json_match_the_model(cli, paper, tmp_path):
    errors = tmp_path / "machines.csv"
    errors.write_text("eps15y,delta23sx\n10,0\n0,5\n-3,2\n")
    points = tmp_path / "points.csv"
    points.write_text("x_mm,y_mm\n0,0\n50,-100\n")
    result = cli("evaluate", paper.path, "--errors", errors, "--points", points)
    assert result.exit_code == 0, result.output
    df = pd.read_csv(io.StringIO(result.output))
    assert list(df.columns) == [
        "row",
        "x_mm",
        "y_mm",
        "err_x_mm",
        "err_y_mm",
        "err_x_px",
        "err_y_px",
    ]
    assert len(df) == 6 and list(df.row) == [1, 1, 2, 2, 3, 3]
    assert list(df.x_mm) == [0, 50] * 3 and list(df.y_mm) == [0, -100] * 3
    # Row 2: delta23sx = 5 um shifts the image by exactly 5 um in x everywhere.
    np.testing.assert_allclose(df.err_x_mm[df.row == 2], 0.005, rtol=1e-9)
    np.testing.assert_allclose(df.err_x_px, df.err_x_mm / 0.0304, rtol=1e-7)
    np.testing.assert_allclose(df.err_y_px, df.err_y_mm / 0.007, rtol=1e-7)
    # Row 1: eps15y = 10 arcsec, first order 455 mm/rad (Table 2).
    assert df.err_x_mm[0] == pytest.approx(455 * 10 * np.pi / 648000, rel=1e-4)
    as_json = json.loads(
        cli("evaluate", paper.path, "--errors", errors, "--points", points, "--json").output
    )
    assert as_json[3]["err_y_mm"] == pytest.approx(df.err_y_mm[3], rel=1e-8)


def test_evaluate_defaults_to_the_field(paper):
    df = tolalloc.evaluate(paper, pd.DataFrame({"eps56x": [30.0]}))
    field = tomllib.loads(paper.path.read_text())["field"]
    assert len(df) == field["nx"] * field["ny"]
    rad = 30 * np.pi / 648000
    J = paper.model.jacobian(paper.field_mm)[1, :, paper.sources.index("eps56x")]
    np.testing.assert_allclose(df.err_y_mm, J * rad, rtol=1e-3)
