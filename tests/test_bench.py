"""The benchmark runs and reports every key; its plain loop agrees with the model."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from tolalloc.bench import plain_loop

KEYS = {
    "exact_per_s",
    "loop_per_s",
    "linear_per_s",
    "ratio_exact_loop",
    "ratio_exact_linear",
    "simulate_1e6_peak_mb",
    "sobol_n4096_s",
    "review_s",
}


def test_quick_benchmark_json_has_the_keys():
    proc = subprocess.run(
        [sys.executable, "-m", "tolalloc.bench", "--quick", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert KEYS <= set(out)
    assert out["quick"] is True and out["exact_per_s"] > 0 and out["loop_per_s"] > 0
    assert out["ratio_exact_loop"] == out["exact_per_s"] / out["loop_per_s"]


def test_the_plain_loop_is_a_second_implementation(paper):
    """The engineer's loop (4x4 products, two-point crossing) against the fused kernel."""
    rng = np.random.default_rng(0)
    scale = np.where(np.array(paper.kinds) == "linear", 0.02, 1e-4)
    E = rng.normal(size=(4, 36)) * scale
    loop = plain_loop(paper, E, paper.field_mm)
    ex, ey = paper.model.image_error(E, paper.field_mm)
    np.testing.assert_allclose(loop[..., 0], ex, atol=1e-11)
    np.testing.assert_allclose(loop[..., 1], ey, atol=1e-11)
