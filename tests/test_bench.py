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

import numpy as np
import pytest

from tolalloc import studies
from tolalloc.bench import TARGETS, plain_loop

RATES = (
    "exact_per_s",
    "loop_per_s",
    "linear_per_s",
    "exact_profiles_per_s",
    "sampling_per_s",
    "exact_closed_form_per_s",
    "exact_profiles_kernel_per_s",
)
RATIOS = ("ratio_exact_loop", "ratio_exact_linear", "ratio_profiles_exact")
LONG = (
    "simulate_1e6_peak_mb",
    "simulate_1e6_s",
    "sobol_n4096_s",
    "sobol_n4096_model_s",
    "review_s",
    "compile_s",
    "allocate_s",
    "allocate_cpk133_s",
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
