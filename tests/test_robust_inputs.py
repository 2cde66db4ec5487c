"""Inputs an outside check of robustness found mishandled (session 8): messages that
mangled the user's text, TOML files that an editor wrote, a validate file without pixel
values, quantiles of small runs."""

from __future__ import annotations

import pytest

import tolalloc


def test_an_error_message_keeps_the_users_text(cli, paper):
    """rich read ':b:' as an emoji code: 'a:b:c' was echoed as 'a🅱c'."""
    result = cli("allocate", paper.path, "--sweep", "a:b:c")
    assert result.exit_code == 2
    assert "'a:b:c'" in result.output


def test_a_byte_order_mark_is_not_a_statement(cli, paper_text, tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + paper_text.encode())
    assert tolalloc.load_study(path).name == "line_scan_paper"
    assert cli("sensitivity", path, "--json").exit_code == 0


def test_a_key_given_twice_is_named_as_such(cli, paper_text, write_study):
    path = write_study(paper_text.replace("\ndelta12y = 10\n", "\ndelta12x = 11\n"))
    result = cli("sensitivity", path)
    assert result.exit_code == 2
    assert "a key given twice" in result.output and str(path) in " ".join(result.output.split())


def test_validate_without_a_pixel_value_is_refused(cli, paper, tmp_path):
    """It printed half a table, then an internal error (exit 1)."""
    path = tmp_path / "m.csv"
    path.write_text("source,value,x_mm,y_mm,x_px,y_px\ndelta12x,5,0,0,,\ndelta12x,6,0,0,,\n")
    result = cli("validate", paper.path, "--measurements", path)
    assert result.exit_code == 2, result.output
    assert "no row has an x_px or y_px value" in result.output
    assert "internal error" not in result.output


@pytest.mark.parametrize("seed", range(12))
def test_a_quantile_never_passes_the_maximum(paper, seed):
    """In a run of a few machines the top quantiles fall in the maximum's histogram bin,
    where interpolation could place them above the maximum itself."""
    sim = tolalloc.simulate(paper, 8, seed=seed)
    for d in "xy":
        q = sim.quantiles[d]
        assert max(v for k, v in q.items() if k != "max") <= q["max"], (d, q)


@pytest.mark.parametrize(
    "old, new, key, words",
    [
        ("nx = 12", "nx = 1000000000", "[field] nx * ny", "at most 4,000,000"),
        ("x_mm = [-100.0, 100.0]", "x_mm = [-100.0, 1e300]", "[field] x_mm[1]", "within +-1e+06"),
        ("k1 = 8.64e-3", "k1 = 1e300", "[camera] k1", "within +-10"),
        ("coverage = 3.0\n", "coverage = 1e-300\n", "[defaults] coverage", "from 0.1 to 100"),
        ("delta12x = 10\n", "delta12x = { band = 10, coverage = 1e9 }\n", "coverage", "0.1 to"),
    ],
)
def test_extreme_numbers_are_refused_at_load(paper_text, write_study, old, new, key, words):
    """Each loaded and ended in a MemoryError (a grid of 10^10 points, built before any check)
    or in NaN and an internal error at the JSON (exit 1)."""
    assert old in paper_text
    with pytest.raises(tolalloc.StudyError) as info:
        tolalloc.load_study(write_study(paper_text.replace(old, new, 1)))
    assert key in info.value.key and words in info.value.detail, info.value


def test_a_grid_at_the_limit_loads(paper_text, write_study):
    from tolalloc.study.reader import MAX_POINTS

    assert MAX_POINTS == 2000 * 2000
    text = paper_text.replace("nx = 12", "nx = 2000").replace("ny = 11", "ny = 2000")
    assert len(tolalloc.load_study(write_study(text)).field_mm) == MAX_POINTS


def test_a_rail_table_beyond_any_band_is_refused(paper_text, write_study, tmp_path):
    (tmp_path / "t.csv").write_text("position_mm,value\n-150,0\n0,1e300\n150,0\n")
    text = paper_text.replace(
        "eps23sx = { band = 5, lock = true }", 'eps23sx = { profile = "table", table = "t.csv" }'
    )
    with pytest.raises(tolalloc.StudyError) as info:
        tolalloc.load_study(write_study(text))
    assert info.value.key == "[tolerances] eps23sx.table" and "at most" in info.value.detail


def test_evaluate_refuses_errors_and_points_beyond_any_machine(paper):
    import pandas as pd

    from tolalloc.errors import ParameterError

    with pytest.raises(ParameterError, match="delta12x: expected at most 1e[+]06 um"):
        tolalloc.evaluate(paper, pd.DataFrame({"delta12x": [1e300]}))
    with pytest.raises(ParameterError, match="eps15y: expected at most 162000 arcsec"):
        tolalloc.evaluate(paper, pd.DataFrame({"eps15y": [1e12]}))
    with pytest.raises(ParameterError, match="within [+]-1e[+]06 mm"):
        tolalloc.evaluate(paper, pd.DataFrame({"delta12x": [1.0]}), [[0.0, 1e300]])
    ok = tolalloc.evaluate(paper, pd.DataFrame({"delta12x": [1e6]}), [[0.0, 0.0]])
    assert ok.err_x_mm.notna().all() and ok.err_y_mm.notna().all()


@pytest.mark.parametrize(
    "line",
    [
        'status = "maybe"',
        "verified_yield = 1.7",
        "verdict_ci = [0.5, 0.99, 0.996]",
        "yield_ci = [0.99, 0.5]",
        "budget_x_px = -1.5",
        'method = "magic"',
        'date = "yesterday"',
        'verified_seed = "abc"',
        "seed = -1",
        "samples = 2.5",
        "yield_target = 1.0",
        "cost = nan",
        'parent_revision = "B/../Z"',
        "surrogate_scale = 0",
        "tolalloc_version = 1",
    ],
)
def test_a_revision_record_is_checked_as_allocate_writes_it(paper_text, write_study, line):
    """Each of these loaded: the provenance a reviewer relies on, unchecked."""
    key = line.split(" = ")[0]
    with pytest.raises(tolalloc.StudyError) as info:
        tolalloc.load_study(write_study(paper_text + f"\n[revision]\n{line}\n"))
    assert info.value.key == f"[revision] {key}" and "expected" in info.value.detail


def test_a_record_as_allocate_writes_it_loads(paper_text, write_study):
    record = """
[revision]
parent_revision = "A"
date = "2026-12-14"
method = "rss"
budget_x_px = 2.0
budget_y_px = inf
yield_target = 0.9973
cost = 12.5
status = "unverified"
verified_yield = 0.9968
yield_ci = [0.995, 0.998]
samples = 16384
verified_samples = 8192
verdict_ci = [0.994, 0.999]
seed = 0
verified_seed = "12345678901234567890"
surrogate_scale = 0.93
tolalloc_version = "0.1.0"
"""
    study = tolalloc.load_study(write_study(paper_text + record))
    assert study.record["status"] == "unverified" and study.record["budget_y_px"] == float("inf")


@pytest.mark.parametrize(
    "n, up, text",
    [
        (100, False, "100 B"),
        (100.7, False, "100 B"),  # whole bytes, rounded up only when asked
        (999.5 * 2**20, False, "1000 MiB"),  # not "1e+03 MiB"
        (100.2, True, "101 B"),
        (2**10, False, "1 KiB"),
        (1.5 * 2**20, False, "1.5 MiB"),
        (344 * 2**20, True, "344 MiB"),  # exact: not rounded up a step
        (344.4 * 2**20, False, "344 MiB"),
        (344.4 * 2**20, True, "345 MiB"),
        (12.41 * 2**20, True, "12.5 MiB"),
        (999.6 * 2**20, False, "1000 MiB"),
        (2**30, True, "1 GiB"),
        (2.004 * 2**30, True, "2.01 GiB"),
        (3 * 2**40, False, "3 TiB"),
        (5 * 2**50, False, "5120 TiB"),
    ],
)
def test_format_bytes(n, up, text):
    """Sizes a message quotes, worked by hand; rounded up, the size quoted is enough."""
    from tolalloc.arguments import format_bytes

    assert format_bytes(n, up=up) == text
    if not up:
        assert format_bytes(n) == text


@pytest.mark.parametrize(
    "line, good",
    [
        ("yield_ci = [0.0, 1.0]", True),  # both ends may be reached
        ("verdict_ci = [0.99, 0.99]", True),  # an interval of one value
        ("yield_ci = [0.5, 1.5]", False),
        ("yield_ci = [true, true]", False),
        ("cost = true", False),
        ("budget_x_px = true", False),
        ("cost = 0.0", True),
        ("verified_yield = 1.0", True),
    ],
)
def test_a_revision_records_numbers_at_their_bounds(paper_text, write_study, line, good):
    text = paper_text + f"\n[revision]\n{line}\n"
    if good:
        assert tolalloc.load_study(write_study(text))
    else:
        with pytest.raises(tolalloc.StudyError, match=line.split(" = ")[0]):
            tolalloc.load_study(write_study(text))


def test_removed_pct_of_columns_with_and_without_raw():
    """100 (1 - cal / raw); 0 where neither has any (at rounding or below); NaN where only
    the calibrated one has."""
    import numpy as np

    from tolalloc.analysis.calibration import ROUNDING_PX, removed_pct

    got = removed_pct([2.0, 2.0, 0.0, 0.0, 0.0], [1.0, 3.0, 0.0, ROUNDING_PX, 1e-3])
    np.testing.assert_array_equal(got[:4], [50.0, -50.0, 0.0, 0.0])
    assert np.isnan(got[4])
