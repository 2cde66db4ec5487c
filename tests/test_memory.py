"""Memory bounded in the field's size: the runs of field points a block is
computed in change no bit, a small ``max_memory`` splits a field into several
runs with the same results as one, and what cannot fit is refused up front
(exit 2, the size needed and the limit, no traceback)."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_refused_in_one_line

import tolalloc
from tolalloc import arguments
from tolalloc.analysis import calibration, montecarlo
from tolalloc.analysis.montecarlo import points_per_block, simulate, simulate_block
from tolalloc.analysis.sampling import space_for
from tolalloc.analysis.sensitivity import calibration_table, jacobian_runs, sensitivity_table
from tolalloc.analysis.stacks import calibrated_runs, calibrated_stacks, stacks
from tolalloc.errors import ParameterError

ROOT = Path(__file__).resolve().parents[1]
CALIBRATED = ROOT / "studies" / "line_scan_paper_calibrated.toml"


def grid(text: str, nx: int, ny: int) -> str:
    """The study's text with an ``nx`` by ``ny`` field."""
    lines = text.splitlines(keepends=True)
    out = []
    for line in lines:
        if line.startswith("nx = ") and not out[-1].startswith("target"):
            line = f"nx = {nx}\n"
        elif line.startswith("ny = "):
            line = f"ny = {ny}\n"
        out.append(line)
    new = "".join(out)
    assert f"nx = {nx}\n" in new and f"ny = {ny}\n" in new
    return new


@pytest.fixture(scope="module")
def studies(tmp_path_factory):
    """The paper machine and its calibrated variant (with measurands) on a 40 x 40 field."""
    tmp = tmp_path_factory.mktemp("memory")
    out = {}
    for name, src in (("raw", ROOT / "studies" / "line_scan_paper.toml"), ("cal", CALIBRATED)):
        path = tmp / f"{name}.toml"
        path.write_text(grid(src.read_text(), 40, 40))
        out[name] = tolalloc.load_study(path)
    return out


def same_stats(a, b):
    assert (a.n, a.within) == (b.n, b.within)
    np.testing.assert_array_equal(a.dense_hist(), b.dense_hist())
    np.testing.assert_array_equal(a.max, b.max)
    np.testing.assert_array_equal(a.moments.mean, b.moments.mean)
    np.testing.assert_array_equal(a.moments.m2, b.moments.m2)
    if a.lengths is not None:
        np.testing.assert_array_equal(a.lengths.mean, b.lengths.mean)
        np.testing.assert_array_equal(a.lengths.m2, b.lengths.m2)


@pytest.mark.parametrize("kind", ["raw", "cal"])
def test_runs_of_points_change_no_bit(studies, kind):
    """A block of machines through the model in runs of 1600, 333, 64 and 7 points."""
    study = studies[kind]
    assert calibration.is_calibrated(study.calibration) == (kind == "cal")
    space = space_for(study)
    whole = simulate_block(study, space, 5, 3, 300, 1600)
    for points in (333, 64, 7):
        same_stats(simulate_block(study, space, 5, 3, 300, points), whole)


def test_calibrated_runs_match_the_fit_over_the_whole_field(studies):
    """The run-by-run residual against calibration.inspection_errors' one fit (BLAS)."""
    study = studies["cal"]
    space = space_for(study)
    rng = montecarlo.block_rng(5, 3)
    machines = space.map(rng.random((300, space.dimension)))
    pixels, lengths = calibration.inspection_errors(study, machines, rng)
    block = simulate_block(study, space, 5, 3, 300, 64)
    worst = np.abs(pixels).max(axis=2)
    np.testing.assert_allclose(block.max[:2], worst.max(axis=1), rtol=1e-12)
    np.testing.assert_allclose(block.max[2], np.abs(lengths).max(), rtol=1e-12)
    np.testing.assert_allclose(block.moments.mean, pixels.mean(axis=1).T, rtol=1e-9, atol=1e-15)


def test_small_memory_limit_splits_the_field_with_the_same_results(studies):
    study = studies["raw"]
    small = "400M"
    assert points_per_block(study, small, 1) < len(study.field_mm) // 3  # several runs
    assert points_per_block(study, "8G", 1) == len(study.field_mm)  # one run
    a = simulate(study, 3000, seed=4, workers=1, max_memory=small)
    b = simulate(study, 3000, seed=4, workers=1, max_memory="8G")
    assert a.to_dict() == b.to_dict()
    np.testing.assert_array_equal(a.mean_px, b.mean_px)
    np.testing.assert_array_equal(a.std_px, b.std_px)
    np.testing.assert_array_equal(a.hist, b.hist)


def test_stacks_and_sensitivities_in_runs_equal_one_jacobian(studies):
    """Runs of points against the whole field's Jacobian in one piece (matrix products)."""
    study = studies["raw"]
    small = "324M"
    assert len(jacobian_runs(study, None, small)) >= 3
    got = stacks(study, max_memory=small)
    assert all(np.array_equal(got[k], v) for k, v in stacks(study, max_memory="8G").items())
    J = tolalloc.jacobian_px(study)
    from tolalloc.analysis.moments import source_bands

    bands = source_bands(study)
    rss = np.sqrt((J * bands.half) ** 2 @ np.ones(len(bands.half)))
    shift = np.abs(J @ bands.mean)  # the paper study has no rail table
    np.testing.assert_allclose(got["rss_px"], shift + rss, rtol=1e-13)
    top = np.abs(J).max(axis=1)  # (2, S)
    # The field as given and rolled by half: the edges, where the maxima lie, in the middle runs.
    for field in (study.field_mm, np.roll(study.field_mm, len(study.field_mm) // 2, axis=0)):
        s = dataclasses.replace(study, field_mm=field)
        table = sensitivity_table(s, small)
        assert table.equals(sensitivity_table(s, "8G"))
        for d, direction in enumerate("xy"):
            rows = table[table.direction == direction]
            np.testing.assert_array_equal(rows.max_abs_px.to_numpy(), top[d])


def test_calibrated_stacks_in_runs_equal_the_whole_field(studies):
    study = studies["cal"]
    assert len(calibrated_runs(study)) >= 1
    small = "360M"
    runs = calibrated_runs(study, small)
    assert len(runs) >= 3
    got = calibrated_stacks(study, max_memory=small)
    fo = calibration.first_order(study, study.calibration)  # one piece, the whole field
    for k, v in fo.stacks(3.0, 1.5).items():
        np.testing.assert_allclose(got[f"{k}_px"], calibration.to_pixels(study, v), rtol=1e-12)
    table = calibration_table(study, small)
    raw, cal, removed, names = calibration.removed_share(study, study.calibration)
    assert list(table.name[table.direction == "x"]) == names
    for d, direction in enumerate("xy"):
        rows = table[table.direction == direction]
        np.testing.assert_allclose(rows.raw_max_px, raw[d], rtol=1e-12)
        np.testing.assert_allclose(rows.calibrated_max_px, cal[d], rtol=1e-12)
        np.testing.assert_allclose(rows.removed_pct, removed[d], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize(
    "value, expected",
    [("2G", 2 * 2**30), ("512M", 512 * 2**20), ("1.5GiB", 3 * 2**29), ("3e9", 3 * 10**9),
     (2**30, 2**30)],
)  # fmt: skip
def test_memory_sizes(value, expected):
    assert arguments.memory("max_memory", value) == expected


@pytest.mark.parametrize("value", ["", "G", "-1G", "lots", "inf", "1K", 0, True, 2.5, 10])
def test_bad_memory_sizes(value):
    with pytest.raises(ParameterError) as err:
        arguments.memory("max_memory", value)
    assert err.value.parameter == "max_memory"


def test_default_is_a_quarter_of_the_machine():
    import os

    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    assert arguments.memory("max_memory", None) == total // 4


def test_a_limit_too_small_names_what_it_needs(studies):
    with pytest.raises(ParameterError) as err:
        points_per_block(studies["raw"], "200M")
    assert err.value.parameter == "max_memory"
    assert "needs at least" in str(err.value) and "limit of 200 MiB" in str(err.value)


@pytest.fixture(scope="module")
def huge(tmp_path_factory):
    """The paper machine on a 1000 x 1000 field (10^6 points)."""
    path = tmp_path_factory.mktemp("huge") / "huge.toml"
    path.write_text(grid((ROOT / "studies" / "line_scan_paper.toml").read_text(), 1000, 1000))
    return path


NEEDS = ("--max-memory:", "needs at least", "more than the limit")


def run(*args):
    t = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-m", "tolalloc", *map(str, args)], capture_output=True, text=True
    )
    return p, time.perf_counter() - t


@pytest.mark.parametrize(
    "args, words",
    [
        (("simulate", "--samples", "2048", "--max-memory", "500M"), [*NEEDS, "of 500 MiB"]),
        (("sensitivity", "--max-memory", "300M"), [*NEEDS, "of 300 MiB"]),
        (("sobol", "--samples", "1024"), ["--samples:", "model evaluations", "1e+10"]),
        (("allocate",), ["surrogate", "field points", "at most"]),
        (("simulate", "--max-memory", "lots"), ["--max-memory:", "expected a size"]),
        # The default target, the field's cell centres: a (2 mt)^2 fit per calibration.
        (("simulate", "--calibration", "affine"), [*NEEDS, "(target of 998001 points)"]),
        (("sensitivity", "--calibration", "affine"), [*NEEDS, "(target of 998001 points)"]),
    ],
    ids=["simulate", "sensitivity", "sobol", "allocate", "bad-size", "cal-simulate", "cal-sens"],
)  # fmt: skip
def test_huge_field_refused_up_front(huge, args, words):
    p, seconds = run(args[0], huge, *args[1:])
    assert_refused_in_one_line(p, words)
    assert seconds < 20  # before any computation


@pytest.mark.parametrize("command", ["sensitivity", "simulate", "sobol", "evaluate"])
def test_bad_max_memory_is_refused_by_every_command(command, tmp_path):
    errors = tmp_path / "errors.csv"
    errors.write_text("eps56x\n30\n")
    extra = ["--errors", errors] if command == "evaluate" else []
    for value in ("lots", "1K"):
        p, _ = run(
            command, ROOT / "studies" / "line_scan_paper.toml", *extra, "--max-memory", value
        )
        assert p.returncode == 2, p.stderr
        assert "Traceback" not in p.stderr and p.stderr.startswith("error: --max-memory:"), p.stderr
        assert p.stdout == ""


def test_evaluate_blocks_from_the_limit_write_the_same_rows(tmp_path):
    """A limit that allows 2048 machines a block and one that allows a handful."""
    from tolalloc.analysis.streaming import evaluate_block

    assert evaluate_block(132, "8G", True) == 2048
    small = evaluate_block(13200, "400M", False)
    assert 2 <= small < 10  # 10 machines: two blocks or more
    errors = tmp_path / "errors.csv"
    rng = np.random.default_rng(1)
    rows = "\n".join(f"{a:.4g},{b:.4g}" for a, b in rng.normal(0, 5, (10, 2)))
    errors.write_text("delta12x,eps56x\n" + rows + "\n")
    points = tmp_path / "points.csv"
    xy = np.column_stack([np.linspace(-90, 90, 13200), np.linspace(-80, 80, 13200)])
    points.write_text("x_mm,y_mm\n" + "\n".join(f"{x:.6g},{y:.6g}" for x, y in xy) + "\n")
    paper = ROOT / "studies" / "line_scan_paper.toml"
    args = ("evaluate", paper, "--errors", errors, "--points", points)
    big, _ = run(*args, "--max-memory", "8G")
    little, _ = run(*args, "--max-memory", "400M")
    assert big.returncode == little.returncode == 0, little.stderr
    assert big.stdout == little.stdout
    assert big.stdout.count("\n") == 10 * 13200 + 1
