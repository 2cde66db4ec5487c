"""Malformed studies and CSVs: one clear message naming the file and the key,
exit code 2, no traceback, nothing written."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

CAMERA_BLOCK = re.compile(r"\[camera\].*?(?=\n\[field\])", re.S)


def edit(text, old, new, count=1):
    assert old in text, old
    return text.replace(old, new, count)


CASES = {
    "toml_syntax": (lambda t: edit(t, "k1 = 8.64e-3", "k1 = = 8.64e-3"), "not valid TOML"),
    "missing_section": (lambda t: CAMERA_BLOCK.sub("", t), "[camera]"),
    "missing_key": (lambda t: edit(t, "focal_length_mm = 72.0\n", ""), "[camera] focal_length_mm"),
    "unknown_key": (lambda t: edit(t, "k1 = 8.64e-3", "k1 = 8.64e-3\nk2 = 0.1"), "'k2'"),
    "unknown_source": (lambda t: edit(t, "delta12x = 10", "delta99x = 10"), "delta99x"),
    "unknown_unit": (lambda t: edit(t, 'linear = "um"', 'linear = "inch"'), "[units] linear"),
    "zero_focal": (
        lambda t: edit(t, "focal_length_mm = 72.0", "focal_length_mm = 0.0"),
        "[camera] focal_length_mm",
    ),
    "negative_focal": (
        lambda t: edit(t, "focal_length_mm = 72.0", "focal_length_mm = -72.0"),
        "positive",
    ),
    "negative_band": (lambda t: edit(t, "delta12x = 10", "delta12x = -10"), "delta12x.band"),
    "nan": (lambda t: edit(t, "k1 = 8.64e-3", "k1 = nan"), "[camera] k1"),
    "inf": (lambda t: edit(t, "pixel_pitch_mm = 0.007", "pixel_pitch_mm = inf"), "pixel_pitch_mm"),
    "string_for_number": (
        lambda t: edit(t, "focal_length_mm = 72.0", 'focal_length_mm = "72"'),
        "expected a number",
    ),
    "empty_field": (
        lambda t: re.sub(r"\[field\].*?ny = 11", "[field]\npoints = []", t, flags=re.S),
        "[field] points",
    ),
    "empty_grid": (lambda t: edit(t, "nx = 11", "nx = 0"), "[field] nx"),
    "duplicate_joint": (lambda t: edit(t, 'name = "34"', 'name = "23"'), "duplicate joint name"),
    "no_prismatic": (
        lambda t: edit(t, 'type = "prismatic"\ntravel_mm = [-150.0, 150.0]', ""),
        "prismatic",
    ),
    "bad_joint_type": (lambda t: edit(t, 'type = "prismatic"', 'type = "revolute"'), "type"),
    "offset_wrong_length": (
        lambda t: edit(t, "offset_mm = [0.0, 0.0, 140.0]", "offset_mm = [0.0, 140.0]"),
        "offset_mm",
    ),
    "object_inside_focal_length": (
        lambda t: edit(t, "offset_mm = [0.0, 0.0, 625.0]", "offset_mm = [0.0, 0.0, 200.0]"),
        "focal length",
    ),
    "travel_too_short": (
        lambda t: edit(t, "travel_mm = [-150.0, 150.0]", "travel_mm = [-50.0, 50.0]"),
        "travel_mm",
    ),
    "budget_not_positive": (lambda t: edit(t, "x_px = 2.0", "x_px = 0.0"), "[budget] x_px"),
    "bad_distribution": (
        lambda t: edit(t, 'distribution = "normal"', 'distribution = "cauchy"'),
        "distribution",
    ),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_malformed_study(case, cli, paper_text, write_study, tmp_path):
    change, expected = CASES[case]
    path = write_study(change(paper_text))
    before = sorted(p.name for p in tmp_path.iterdir())
    result = cli("sensitivity", path)
    assert result.exit_code == 2, result.output
    message = result.output
    assert "Traceback" not in message
    assert str(path) in message
    assert expected in message, message
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_missing_study_file(cli, tmp_path):
    result = cli("sensitivity", tmp_path / "nope.toml")
    assert result.exit_code == 2
    assert "nope.toml" in result.output and "cannot read" in result.output


CSV_CASES = {
    "unknown_column": ("delta12x,eps99q\n1,2\n", "eps99q"),
    "non_numeric": ("delta12x,eps15y\n1,2\n3,abc\n", "row 2"),
    "empty": ("", "not a readable CSV"),
}


@pytest.mark.parametrize("case", sorted(CSV_CASES))
def test_malformed_errors_csv(case, cli, tmp_path, paper):
    text, expected = CSV_CASES[case]
    path = tmp_path / "errors.csv"
    path.write_text(text)
    result = cli("evaluate", paper.path, "--errors", path)
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert "errors.csv" in result.output and expected in result.output


def test_malformed_points_csv(cli, tmp_path, paper):
    errors = tmp_path / "e.csv"
    errors.write_text("delta12x\n1\n")
    points = tmp_path / "p.csv"
    points.write_text("x_mm\n1\n")
    result = cli("evaluate", paper.path, "--errors", errors, "--points", points)
    assert result.exit_code == 2 and "y_mm" in result.output and "p.csv" in result.output


def test_console_script_prints_no_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[study\n")
    proc = subprocess.run(
        [sys.executable, "-m", "tolalloc", "sensitivity", str(bad)], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr + proc.stdout
    assert "bad.toml" in proc.stderr and proc.stdout == ""


PROFILE_CASES = {
    "unknown_distribution": ('eps15y = { band = 20, distribution = "cauchy" }', "distribution"),
    "unknown_profile": ('delta23sy = { band = 3, profile = "spline" }', "profile"),
    "zero_band": ("eps15y = 0", "greater than zero"),
    "empty_asymmetric_band": ("eps15y = { band = [2, 2] }", "lower < upper"),
    "shift_outside_band": ("eps15y = { band = 20, shift = 25 }", "outside"),
    "profile_on_static_source": ('eps15y = { band = 3, profile = "polynomial" }', "guide rail"),
    "periodic_without_period": ('delta23sx = { band = 3, profile = "periodic" }', "period_mm"),
    "polynomial_degree": ('delta23sy = { band = 3, profile = "polynomial", degree = 0 }', "degree"),
    "table_missing": ('eps23sy = { profile = "table", table = "nope.csv" }', "nope.csv"),
    "table_short": ('eps23sy = { profile = "table", table = "short.csv" }', "at least two rows"),
    "table_not_covering": ('eps23sy = { profile = "table", table = "part.csv" }', "whole travel"),
    "table_unordered": ('eps23sy = { profile = "table", table = "unordered.csv" }', "increasing"),
    "table_text": ('eps23sy = { profile = "table", table = "text.csv" }', "row 2"),
    "table_columns": ('eps23sy = { profile = "table", table = "columns.csv" }', "value"),
}
TABLES = {
    "short.csv": "position_mm,value\n0,1\n",
    "part.csv": "position_mm,value\n-100,0\n100,1\n",
    "unordered.csv": "position_mm,value\n-200,0\n200,1\n100,2\n",
    "text.csv": "position_mm,value\n-200,0\n200,x\n",
    "columns.csv": "position_mm,height\n-200,0\n200,1\n",
}


@pytest.mark.parametrize("case", sorted(PROFILE_CASES))
def test_malformed_tolerance(case, cli, paper_text, write_study, tmp_path):
    line, expected = PROFILE_CASES[case]
    for name, text in TABLES.items():
        (tmp_path / name).write_text(text)
    name = line.split(" = ")[0]
    text = re.sub(rf"^{name} = .*$", line, paper_text, count=1, flags=re.M)
    assert line in text
    path = write_study(text)
    before = sorted(p.name for p in tmp_path.iterdir())
    result = cli("simulate", path, "--samples", "100")
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert expected in result.output and name in result.output, result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == before


@pytest.mark.parametrize("samples", ["0", "-5", "1.5", "many", "1e-3"])
def test_bad_sample_count(cli, paper, samples):
    result = cli("simulate", paper.path, "--samples", samples)
    assert (
        result.exit_code == 2 and "--samples" in result.output and "Traceback" not in result.output
    )


def test_no_tolerances_to_vary(cli, paper_text, write_study):
    path = write_study(
        paper_text.split("[tolerances]")[0] + "[tolerances]\neps15y = { value = 3 }\n"
    )
    result = cli("simulate", path, "--samples", "100")
    assert result.exit_code == 2 and "no tolerances to vary" in result.output
