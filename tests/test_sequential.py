"""Sequential verification against its promises, on synthetic Bernoulli streams."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from tolalloc.analysis.sequential import (
    FAIL,
    PASS,
    UNDECIDED,
    SequentialTest,
    confidence_sequence,
    decide,
    samples_needed,
)
from tolalloc.errors import ParameterError

BLOCK = 2048


def run(target, true_yield, rng, alpha=0.05, max_samples=64 * BLOCK):
    test = SequentialTest(target, alpha, max_samples)
    while True:
        verdict = test.update(BLOCK, rng.binomial(BLOCK, 1.0 - true_yield))
        if verdict.decision is not None:
            return verdict


def first_decisions(target, true_yield, rng, runs, looks=64, alpha=0.05):
    """Where each of ``runs`` streams stops: the first look at which decide() decides."""
    failures = np.cumsum(rng.binomial(BLOCK, 1.0 - true_yield, (runs, looks)), axis=1)
    n = BLOCK * np.arange(1, looks + 1)
    verdicts = decide(failures, n, target, alpha)
    decided = verdicts != None  # noqa: E711 (object array)
    first = np.where(decided.any(axis=1), decided.argmax(axis=1), -1)
    return np.array([verdicts[i, k] if k >= 0 else None for i, k in enumerate(first)])


@pytest.mark.parametrize("target", [0.9973, 0.99, 0.9999])
def test_a_design_exactly_at_target_rarely_passes(target):
    # The boundary is the worst case for a false pass: the rate must stay under alpha
    # however often the run looks (here after every block, up to 64 looks).
    runs, alpha = 20_000, 0.05
    stops = first_decisions(target, target, np.random.default_rng(11), runs, alpha=alpha)
    passes = int(np.sum(stops == PASS))
    assert passes <= stats.binom.ppf(0.999, runs, alpha)
    # The class, fed the same blocks one by one, stops at the same look with the same verdict.
    rng = np.random.default_rng(5)
    blocks = rng.binomial(BLOCK, 1.0 - target, (40, 64))
    cumulative = decide(np.cumsum(blocks, axis=1), BLOCK * np.arange(1, 65), target, alpha)
    for row, verdicts in zip(blocks, cumulative, strict=True):
        test = SequentialTest(target, alpha, 64 * BLOCK)
        stop = next(v for v in (test.update(BLOCK, f) for f in row) if v.decision is not None)
        k = stop.samples // BLOCK - 1
        expected = verdicts[k] if verdicts[k] is not None else UNDECIDED
        assert stop.decision == expected and all(v is None for v in verdicts[:k])


def test_peeking_with_a_fixed_n_interval_would_not_hold_its_rate():
    # Control: the same 64 looks with Wilson's fixed-n 95 % interval pass the boundary
    # design far more often than 5 %, which is why a confidence sequence is needed.
    target, runs = 0.99, 4000
    rng = np.random.default_rng(12)
    f = np.cumsum(rng.binomial(BLOCK, 1 - target, (runs, 64)), axis=1)
    n = BLOCK * np.arange(1, 65)
    z = stats.norm.ppf(0.975)
    p = (n - f) / n
    centre = (p + z**2 / (2 * n)) / (1 + z**2 / n)
    half = z / (1 + z**2 / n) * np.sqrt(p * (1 - p) / n + z**2 / (4 * n**2))
    assert np.mean(((centre - half) > target).any(axis=1)) > 0.08


def test_a_good_design_passes_early_and_a_bad_one_fails():
    rng = np.random.default_rng(13)
    good = [run(0.9973, 0.9995, rng) for _ in range(50)]
    assert all(v.decision == PASS for v in good)
    assert np.median([v.samples for v in good]) <= 4 * BLOCK
    bad = [run(0.9973, 0.990, rng) for _ in range(50)]
    assert all(v.decision == FAIL for v in bad)


def test_indistinguishable_design_stops_undecided_at_the_maximum():
    rng = np.random.default_rng(14)
    v = run(0.9973, 0.9973, rng, max_samples=8 * BLOCK)
    assert v.decision in (UNDECIDED, FAIL, PASS) and v.samples <= 8 * BLOCK
    outcomes = [run(0.9973, 0.9973, rng, max_samples=4 * BLOCK).decision for _ in range(40)]
    assert outcomes.count(UNDECIDED) >= 30


def test_interval_covers_the_fixed_n_exact_interval():
    # Anytime validity costs width: at any single n the sequence is at least as wide
    # as the Clopper-Pearson interval at the same level.
    for failures, n in [(0, 5000), (3, 5000), (40, 10000), (500, 20000)]:
        lo, hi = confidence_sequence(failures, n, 0.05, 0.0027)
        cp = stats.binomtest(failures, n).proportion_ci(0.95, method="exact")
        assert lo <= cp.low + 1e-12 and hi >= cp.high - 1e-12
        assert lo <= failures / n <= hi


def test_flawless_design_needs_about_as_many_machines_as_wilson():
    # With no failure, Wilson's 95 % lower bound passes 99.73 % from about 1 420
    # machines; the sequence, valid at every look, needs somewhat more, not orders more.
    n = samples_needed(0.9973)
    wilson = next(
        k
        for k in range(100, 5000, 10)
        if stats.binomtest(k, k).proportion_ci(0.95, method="wilson").low > 0.9973
    )
    assert wilson < n < 2 * wilson
    assert confidence_sequence(0, n, 0.05, 0.0027)[1] < 0.0027
    assert confidence_sequence(0, n - 1, 0.05, 0.0027)[1] >= 0.0027


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"target": 1.0}, "target"),
        ({"target": 0.9, "alpha": 0}, "alpha"),
        ({"target": 0.9, "max_samples": 0}, "max_samples"),
    ],
)
def test_arguments_are_checked(kwargs, name):
    with pytest.raises(ParameterError) as err:
        SequentialTest(**kwargs)
    assert err.value.parameter == name
