"""Malformed studies and CSVs: one clear message naming the file and the key,
exit code 2, no traceback, nothing written."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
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
    "empty_grid": (lambda t: edit(t, "ny = 11", "ny = 0"), "[field] ny"),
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
    # it names the report: '..' loaded, then review blamed --output for a hidden file
    "hidden_name": (
        lambda t: edit(t, 'name = "line_scan_paper"', 'name = ".."'),
        "[study] name: expected letters",
    ),
    # a revision names the next revision's file: '/' wrote outside --out, a space did not load
    "revision_with_a_slash": (
        lambda t: edit(t, 'revision = "A"', 'revision = "B/../../Z"'),
        "[study] revision: expected letters",
    ),
    "revision_with_a_space": (
        lambda t: edit(t, 'revision = "A"', 'revision = "rev C"'),
        "[study] revision: expected letters",
    ),
    "revision_led_by_a_dot": (
        lambda t: edit(t, 'revision = "A"', 'revision = ".B"'),
        "[study] revision: expected letters",
    ),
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
    # pandas would take the first field as an index and shift every value a column over
    "longer_rows": ("delta12x,eps15y\n10,0,7\n1,2,3\n", "more fields than the header"),
    "longer_rows_later": ("delta12x\n" + "1\n" * 3000 + "1,2\n" * 2, "readable CSV"),
    "one_column_twice": ("delta12x,eps15y,delta12x\n1,2,3\n", "delta12x: the column appears"),
    "numbered_unknown": ("eps15y,delta12x.5\n1,2\n", "delta12x.5: unknown column"),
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
    points.write_text("x_mm,y_mm\n0,0,20\n")  # read as the point (0, 20) once
    result = cli("evaluate", paper.path, "--errors", errors, "--points", points)
    assert result.exit_code == 2 and "more fields than the header" in result.output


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
    # beyond a metre or 45 degrees (1e200 um once overflowed into an internal error)
    "band_beyond_a_metre": ("delta12x = 2e6", "delta12x.band: expected at most 1e+06 um (1000"),
    "angle_beyond_45_deg": ("eps15y = [-1, 2e5]", "eps15y.band: expected at most 162000 arcsec"),
    "value_beyond_a_metre": ("delta12x = { value = -1.5e6 }", "delta12x.value: expected at most"),
    "huge_band": ("delta12x = 1e200", "got 1e+200"),
    "max_beyond_a_metre": ("delta12x = { band = 10, max = 2e6 }", "delta12x.max: expected at"),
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


@pytest.mark.parametrize(
    "entry, message",
    [
        ("{ band = 10, max = 8 }", "half-band 10 is above its own max = 8"),
        ("{ band = [-1, 2], min = 2, max = 40 }", "half-band 1.5 is below its own min = 2"),
    ],
)
def test_band_outside_its_own_bounds_loads_with_a_warning(paper_text, write_study, entry, message):
    """A drawing outside its bounds is what a review is for: it loads, and says so."""
    import tolalloc
    from tolalloc.study.types import StudyWarning

    path = write_study(re.sub(r"^delta12x = .*$", f"delta12x = {entry}", paper_text, flags=re.M))
    with pytest.warns(StudyWarning) as caught:
        study = tolalloc.load_study(path)
    assert len(caught) == 1
    text = str(caught[0].message)
    assert str(path) in text and "[tolerances] delta12x" in text and message in text, text
    assert study.tolerances["delta12x"].bound_warning == message


def test_band_within_its_bounds_loads_quietly(paper_text, write_study):
    import warnings

    import tolalloc

    line = "delta12x = { band = 10, min = 10, max = 10.5 }"
    path = write_study(re.sub(r"^delta12x = .*$", line, paper_text, flags=re.M))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        study = tolalloc.load_study(path)
    assert study.tolerances["delta12x"].bound_warning is None


def test_study_problems_raise_study_errors(paper_text, write_study, tmp_path):
    """Both the study file's and a rail table's problems are StudyErrors with a location."""
    import tolalloc
    from tolalloc.errors import StudyError

    path = write_study(paper_text.replace("delta12x = 10", "delta12x = -10"))
    with pytest.raises(StudyError) as info:
        tolalloc.load_study(path)
    assert info.value.path == str(path) and info.value.key == "[tolerances] delta12x.band"
    (tmp_path / "short.csv").write_text("position_mm,value\n0,1\n")
    line = 'eps23sy = { profile = "table", table = "short.csv" }'
    path = write_study(re.sub(r"^eps23sy = .*$", line, paper_text, flags=re.M), "t.toml")
    with pytest.raises(StudyError, match="short.csv.*at least two rows"):
        tolalloc.load_study(path)


@pytest.mark.parametrize(
    "name, kind", [("delta12x", "linear"), ("delta23sz", "linear"), ("eps56y", "angular")]
)
def test_source_kind(paper, name, kind):
    from tolalloc.study.units import source_kind

    assert source_kind(name) == kind
    assert paper.kinds[paper.sources.index(name)] == kind


ENTRY_CASES = {
    "band_of_three": ("{ band = [1, 2, 3] }", "delta12x.band", "got a list of 3"),
    "band_text": ('{ band = ["a", 2] }', "delta12x.band[0]", "expected a number"),
    "band_text_scalar": ('{ band = "ten" }', "delta12x.band", "expected a number"),
    "lock_text": ('{ band = 10, lock = "yes" }', "delta12x.lock", "expected true or false"),
    "min_negative": ("{ band = 10, min = -1 }", "delta12x min", "positive"),
    "max_zero": ("{ band = 10, max = 0 }", "delta12x max", "positive"),
    "min_not_below_max": ("{ band = 10, min = 5, max = 5 }", "delta12x.min", "min < max"),
    "value_and_lock": ("{ value = 3, lock = true }", "[tolerances] delta12x", "needs a band"),
    "value_and_band": ("{ value = 3, band = 2 }", "[tolerances] delta12x", "fixed 'value'"),
    "cost_model": ('{ band = 10, cost = { model = "cubic" } }', "delta12x.cost", "cubic"),
    "no_band": ('{ distribution = "uniform" }', "delta12x.band", "missing required key"),
    "shift_text": ('{ band = 10, shift = "x" }', "delta12x shift", "expected a number"),
    "shift_at_upper": ("{ band = 10, shift = 10 }", "delta12x.shift", "outside [-10, 10]"),
    "shift_at_lower": ("{ band = 10, shift_fraction = -1 }", "delta12x.shift", "outside"),
}


@pytest.mark.parametrize("case", sorted(ENTRY_CASES))
def test_malformed_entry_names_its_key(case, paper_text, write_study):
    import tolalloc
    from tolalloc.errors import StudyError

    entry, key, message = ENTRY_CASES[case]
    path = write_study(re.sub(r"^delta12x = .*$", f"delta12x = {entry}", paper_text, flags=re.M))
    with pytest.raises(StudyError) as info:
        tolalloc.load_study(path)
    assert info.value.path == str(path)
    assert key in info.value.key and message in str(info.value), str(info.value)


def test_unknown_source_names_the_chains_joints(paper_text, write_study):
    import tolalloc
    from tolalloc.errors import StudyError

    path = write_study(paper_text.replace("delta12x = 10", "delta99x = 10"))
    with pytest.raises(
        StudyError,
        match=r"\[tolerances\] delta99x: unknown source 'delta99x' "
        r"\(did you mean 'delta\d\dx'\?\); "
        r"a source is delta or eps, a joint's name and x, y or z, and the chain's joints are "
        r"12, 23, 23s, 34, 15, 56$",
    ):
        tolalloc.load_study(path)


def test_unknown_source_without_joints_lists_the_sources():
    from tolalloc.study.tolerances import unknown_source

    sources = [f"delta{j}{a}" for j in range(1, 4) for a in "xyz"]
    assert unknown_source("delta1X", sources) == (
        "unknown source 'delta1X' (did you mean 'delta1x'?); the chain's sources are "
        "delta1x, delta1y, delta1z, delta2x, delta2y, delta2z, ... (9 in all)"
    )


def test_allocation_keys_are_read(with_tolerances):
    """Lock, bounds and an own cost model, whose unset fields come from its kind's default."""
    from tolalloc.study.costs import CostModel

    study = with_tolerances(
        'delta12x = { band = 10, min = 2, max = 40, cost = { model = "spotts" } }\n'
        'eps15y = { band = 20, lock = true, cost = { model = "spotts" } }\neps15x = 5\n'
        "delta12y = { band = 10, lock = true }\n",
        replace=[
            (
                '[costs.angular]\nmodel = "reciprocal"\nA = 0.0\nB = 10.0',
                '[costs.angular]\nmodel = "reciprocal"\nA = 0.5\nB = 30.0',
            )
        ],
    )
    d, e, plain = (study.tolerances[s] for s in ("delta12x", "eps15y", "eps15x"))
    assert (d.locked, d.min_band, d.max_band) == (False, 2.0, 40.0)
    assert (e.locked, e.min_band, e.max_band) == (True, None, None)
    assert d.cost == CostModel(model="spotts", A=0.0, B=10.0)
    assert e.cost == CostModel(model="spotts", A=0.5, B=30.0)
    assert plain.cost is None and not plain.locked
    assert study.tolerances["delta12y"].cost is None


def test_cost_defaults_when_the_study_names_none(paper_text, write_study):
    import tolalloc
    from tolalloc.study.costs import CostModel

    text, count = re.subn(r"\[costs\.(linear|angular)\]\n(?:[^\[\n][^\n]*\n|\n)*", "", paper_text)
    assert count == 2 and "[costs" not in text
    study = tolalloc.load_study(write_study(text))
    assert study.costs == {"linear": CostModel(), "angular": CostModel()}


def test_unknown_cost_kind_and_default_degree(paper_text, write_study, with_tolerances):
    import tolalloc
    from tolalloc.errors import StudyError

    path = write_study(paper_text.replace("[costs.angular]", "[costs.volume]"))
    with pytest.raises(StudyError) as info:
        tolalloc.load_study(path)
    assert info.value.key == "[costs]" and "'volume'" in str(info.value)
    study = with_tolerances('delta23sy = { band = 3, profile = "polynomial" }\n')
    assert study.tolerances["delta23sy"].degree == 3  # the README's default


@pytest.mark.parametrize(
    "line, key, message",
    [
        ('delta23sx = { band = 3, profile = "periodic", period_mm = -5 }', "period_mm", "positive"),
        (
            'delta23sy = { band = 3, profile = "polynomial", degree = 13 }',
            "delta23sy degree",
            "1 to 12",
        ),
    ],
)
def test_malformed_profile_names_its_key(paper_text, write_study, line, key, message):
    import tolalloc
    from tolalloc.errors import StudyError

    name = line.split(" = ")[0]
    path = write_study(re.sub(rf"^{name} = .*$", line, paper_text, flags=re.M))
    with pytest.raises(StudyError) as info:
        tolalloc.load_study(path)
    assert key in info.value.key and message in str(info.value), str(info.value)


def test_raw_point_field_near_the_travel_end_loads(paper_text, write_study, cli):
    """A raw study never uses its default target, so a point field inside the travel loads
    even where that target (the field shifted by half its spacing) would leave the travel;
    fitting a model to it (--calibration) then names the default target and what to add."""
    import tolalloc
    from tolalloc.errors import StudyError

    grid = "x_mm = [-100.0, 100.0]\ny_mm = [-100.0, 100.0]\nnx = 12\nny = 11"
    text = edit(paper_text, grid, "points = [[0.0, 0.0], [140.0, 0.0]]")
    study = tolalloc.load_study(write_study(text))  # its default target reaches x = 210 mm
    assert np.abs(study.calibration.target_mm[:, 0]).max() > 150.0
    with pytest.raises(StudyError, match=r"default target.*outside the travel.*give a"):
        study.with_calibration("offset")
    r = cli("simulate", write_study(text, "c.toml"), "--samples", 64, "--calibration", "offset")
    assert r.exit_code == 2 and "default target" in r.output
    given = text + "\n[calibration]\ntarget = { points = [[200.0, 0.0]] }\n"
    with pytest.raises(StudyError, match=r"\[calibration\] target.*outside the travel") as e:
        tolalloc.load_study(write_study(given, "g.toml"))
    assert "default target" not in str(e.value)  # a target the study gave is checked as given


def test_a_band_of_exactly_a_metre_loads(paper_text, write_study):
    """The limit itself is allowed: 1e6 um, and 45 degrees = 162000 arcsec."""
    import tolalloc

    text = re.sub(r"^delta12x = .*$", "delta12x = 1e6", paper_text, count=1, flags=re.M)
    text = re.sub(r"^eps15y = .*$", "eps15y = 162000", text, count=1, flags=re.M)
    study = tolalloc.load_study(write_study(text))
    assert study.tolerances["delta12x"].upper == 1e6 and study.tolerances["eps15y"].upper == 162000
