"""The benchmark runs and reports every key; its plain loop agrees with the model.

Timings are never asserted (they depend on the machine and its load): the test
checks what can be wrong whatever the speed, the keys, their kinds and signs,
the skipped runs, and the two implementations' agreement.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from types import SimpleNamespace

import numpy as np
import pytest

import tolalloc
from tolalloc import bench, studies
from tolalloc.bench import TARGETS, plain_loop

RATES = (
    "exact_per_s",
    "loop_per_s",
    "linear_per_s",
    "exact_profiles_per_s",
    "sampling_per_s",
    "exact_closed_form_per_s",
    "exact_profiles_kernel_per_s",
    "calibrated_mc_evals_per_s",
    "raw_mc_evals_per_s",
)
RATIOS = ("ratio_exact_loop", "ratio_exact_linear", "ratio_profiles_exact", "ratio_calibrated_mc")
LONG = (
    "simulate_1e6_peak_mb",
    "simulate_1e6_s",
    "sobol_n4096_s",
    "sobol_n4096_model_s",
    "review_s",
    "compile_s",
    "allocate_s",
    "allocate_cpk133_s",
    "review_compute_s",
    "sensitivity_1e6_points_peak_mb",
    "sensitivity_1e6_points_s",
    "simulate_2048_1e6_points_peak_mb",
    "simulate_2048_1e6_points_s",
    "evaluate_json_1e5_peak_mb",
    "evaluate_json_1e5_s",
)


@pytest.fixture(scope="module")
def quick():
    proc = subprocess.run(
        [sys.executable, "-m", "tolalloc.bench", "--quick", "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_quick_benchmark_reports_every_key(quick):
    expected = {"quick", "study", "field_points", "loop_vs_exact_max_diff_mm", "skipped"}
    assert set(quick) == expected | set(RATES) | set(RATIOS) | set(LONG)
    assert quick["quick"] is True
    # The paper study, found as package data (so an installed wheel benchmarks too).
    assert quick["study"] == str(studies.path("line_scan_paper"))
    field = tomllib.loads(studies.path("line_scan_paper").read_text())["field"]
    assert quick["field_points"] == field["nx"] * field["ny"]


def test_quick_benchmark_values_are_finite_and_positive(quick):
    for key in RATES + RATIOS:
        value = quick[key]
        assert isinstance(value, float) and math.isfinite(value) and value > 0, key
    assert set(TARGETS) <= set(quick)


def test_quick_benchmark_skips_exactly_the_long_runs(quick):
    assert all(quick[key] is None for key in LONG)
    assert set(quick["skipped"]) <= set(LONG) and quick["skipped"]


def test_the_benchmarked_loop_agrees_with_the_kernel(quick):
    """The benchmark compares two implementations of one model: they must agree."""
    diff = quick["loop_vs_exact_max_diff_mm"]
    assert math.isfinite(diff) and 0 <= diff < 1e-9


def test_the_plain_loop_is_a_second_implementation(paper):
    """The engineer's loop (4x4 products, two-point crossing) against the fused kernel."""
    rng = np.random.default_rng(0)
    scale = np.where(np.array(paper.kinds) == "linear", 0.02, 1e-4)
    E = rng.normal(size=(4, 36)) * scale
    loop = plain_loop(paper, E, paper.field_mm)
    ex, ey = paper.model.image_error(E, paper.field_mm)
    np.testing.assert_allclose(loop[..., 0], ex, atol=1e-11)
    np.testing.assert_allclose(loop[..., 1], ey, atol=1e-11)


def test_calibrated_rate_counts_each_run_its_points_and_keeps_the_best(monkeypatch):
    """The ratio from two independent timings, on a clock whose costs the test sets.

    A fake block advances the clock by (machines x points it evaluates x cost per
    evaluation), the points counted here from the studies' files: the calibrated
    study at its target, field and the measured lengths' ends, the raw one at its
    field. The first timed repetition of each is slowed (a busy machine), so only
    the best of each gives the costs' ratio; a rate counting other points, or
    both runs timed on one study, gives another.
    """
    from tolalloc.analysis import montecarlo

    cal = tolalloc.load_study(studies.path("line_scan_paper_calibrated"))
    raw = tolalloc.load_study(studies.path("line_scan_paper"))
    n_cal = len(cal.calibration.target_mm) + len(cal.field_mm) + 2 * len(cal.calibration.measurands)
    evals = {cal.name: n_cal, raw.name: len(raw.field_mm)}
    cost = {cal.name: 1e-6, raw.name: 1.25e-6}  # s per evaluation: raw is the slower here
    now, calls = [0.0], []

    def fake_block(study, space, seed, index, size, points=None):
        calls.append((study.name, size))
        timed = sum(1 for n, sz in calls if n == study.name and sz == size)
        slow = 3.0 if size != 64 and timed <= (1 if study.name == cal.name else 4) else 1.0
        now[0] += size * evals[study.name] * cost[study.name] * slow

    monkeypatch.setattr(montecarlo, "simulate_block", fake_block)
    monkeypatch.setattr(bench, "time", SimpleNamespace(perf_counter=lambda: now[0]))
    out = bench.calibrated_rates(quick=True)
    assert out["calibrated_mc_evals_per_s"] == pytest.approx(1e6, rel=1e-12)
    assert out["raw_mc_evals_per_s"] == pytest.approx(0.8e6, rel=1e-12)
    assert out["ratio_calibrated_mc"] == pytest.approx(1.25, rel=1e-12)
    assert {n for n, _ in calls} == {cal.name, raw.name}
