"""Verification of bands: sequential Monte Carlo and importance sampling, against the
closed form of one linear normal source at one point, P(out) = 2 Phi(-B / sigma)."""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy import stats

import tolalloc
from tolalloc.analysis.backends import LocalBackend
from tolalloc.analysis.montecarlo import BLOCK_SIZE, block_rng
from tolalloc.analysis.sequential import decide, samples_needed
from tolalloc.analysis.surrogate import Stackup, Surrogate
from tolalloc.analysis.verification import (
    IMPORTANCE,
    RARE,
    SEQUENTIAL,
    SEQUENTIAL_MC,
    Trial,
    Verifier,
    derived_seed,
    importance,
    plan,
    sequential,
)

SIGMA_PX = 10.0 / 3.0 * 1e-3 / 0.0304  # band 10 um = 3 sigma; x px per mm = 1 / scan pitch
FIXED_RUN = 16384  # machines of the fixed-size verification this replaces
CPK133 = 0.999937


@pytest.fixture
def one_point(write_study, paper_text):
    """One linear normal source at one point, x budget ``k_sigma`` standard deviations."""

    def make(k_sigma, target, name="study.toml"):
        text = re.sub(
            r"\[field\].*?(?=\n\[budget\])",
            "[field]\npoints = [[0.0, 0.0]]\n",
            paper_text,
            flags=re.S,
        )
        text = text.replace("x_px = 2.0", f"x_px = {float(k_sigma * SIGMA_PX)!r}")
        text = text.replace("y_px = 2.0", "y_px = 100.0").replace(
            "yield = 0.9973", f"yield = {target!r}"
        )
        text = text[: text.index("[tolerances]")] + "[tolerances]\ndelta12x = 10\n"
        return tolalloc.load_study(write_study(text, name))

    return make


def out_rate(k_sigma):
    return 2 * stats.norm.sf(k_sigma)


def verifier(study, samples=BLOCK_SIZE, seed=0, backend=None):
    return Verifier(study, Surrogate(Stackup.of(study, "rss", 3.0)), samples, seed, backend=backend)


def test_the_synthetic_study_is_the_closed_form(one_point):
    study = one_point(2.0, 0.99)
    sim = tolalloc.simulate(study, 65536, seed=4)
    p = out_rate(2.0)
    assert abs((1 - sim.yield_) - p) < 4 * np.sqrt(p * (1 - p) / sim.samples)


def test_a_design_clearly_above_target_passes_early(one_point):
    study = one_point(3.5, 0.99)  # 465 ppm out against 1 % allowed
    v = verifier(study)
    trial = v.given([10.0], 1.0)
    assert trial.passed and trial.decision == "pass" and trial.method == SEQUENTIAL_MC
    assert trial.simulation.samples < FIXED_RUN and trial.simulation.samples < v.plan.max_samples
    lo, hi = trial.interval
    assert lo >= 0.99 and hi >= 1 - out_rate(3.5)
    assert v.attempts[-1].samples == trial.simulation.samples and v.attempts[-1].passed


def test_a_design_clearly_below_target_fails_early(one_point):
    study = one_point(2.0, 0.99)  # 4.6 % out against 1 % allowed
    trial = verifier(study).given([10.0], 1.0)
    assert not trial.passed and trial.decision == "fail"
    assert trial.simulation.samples < FIXED_RUN
    assert trial.interval[1] < 0.99 and trial.interval[0] <= 1 - out_rate(2.0)


def test_a_design_at_the_target_is_left_unverified_at_the_maximum(one_point):
    k = stats.norm.isf(0.005)  # exactly 1 % out: no verdict can be sure
    study = one_point(k, 0.99)
    v = verifier(study)
    assert v.plan.max_samples == BLOCK_SIZE * -(-SEQUENTIAL["multiple"] * 473 // BLOCK_SIZE)
    trial = v.given([10.0], 1.0)
    assert trial.decision == "undecided" and not trial.passed
    assert trial.simulation.samples == v.plan.max_samples
    assert trial.interval[0] < 0.99 < trial.interval[1]


def test_wrong_passes_stay_below_alpha(one_point):
    """A design 20 % worse than allowed, over many seeds: passed at most alpha of the time."""
    study = one_point(stats.norm.isf(0.006), 0.99)  # 1.2 % out
    runs = 40
    passes = sum(
        sequential(study, s, 16 * BLOCK_SIZE, backend=LocalBackend(1))[1].decision == "pass"
        for s in range(runs)
    )
    assert passes <= stats.binom.ppf(0.999, runs, SEQUENTIAL["alpha"])


def test_the_result_is_the_fixed_run_it_stopped_at(one_point):
    study = one_point(3.0, 0.99)
    sim, verdict = sequential(study, 7, 32 * BLOCK_SIZE)
    fixed = tolalloc.simulate(study, verdict.samples, seed=7)
    assert sim.samples == verdict.samples == fixed.samples
    assert sim.within == fixed.within and sim.yield_ci == fixed.yield_ci
    np.testing.assert_array_equal(sim.hist, fixed.hist)
    np.testing.assert_array_equal(sim.mean_px, fixed.mean_px)


def test_it_stops_at_the_first_block_whose_prefix_decides(one_point):
    """The oracle: fixed runs of 1, 2, ... blocks and the vectorised verdict."""
    study = one_point(2.4, 0.99)  # 1.6 % out: a few blocks to fail
    sim, verdict = sequential(study, 0, 32 * BLOCK_SIZE, backend=LocalBackend(2))
    verdicts = []
    for j in range(1, verdict.samples // BLOCK_SIZE + 1):
        fixed = tolalloc.simulate(study, j * BLOCK_SIZE, seed=0)
        verdicts.append(decide(fixed.samples - fixed.within, fixed.samples, 0.99, 0.05)[()])
    assert verdicts[-1] == verdict.decision == "fail" and set(verdicts[:-1]) == {None}
    assert len(verdicts) == 3  # odd: the last batch's second block is dropped
    assert sim.within == fixed.within


def test_same_seed_same_bits_whatever_the_threads(one_point):
    study = one_point(2.6, 0.99)  # near the boundary: many blocks, batches cut mid-way
    one = sequential(study, 3, 20 * BLOCK_SIZE + 5, backend=LocalBackend(1))
    two = sequential(study, 3, 20 * BLOCK_SIZE + 5, backend=LocalBackend(2))
    assert one[1] == two[1] and one[1].samples > 2 * BLOCK_SIZE
    np.testing.assert_array_equal(one[0].hist, two[0].hist)
    np.testing.assert_array_equal(one[0].std_px, two[0].std_px)
    rare = one_point(4.5, CPK133, "rare.toml")
    a = importance(rare, 3, BLOCK_SIZE, backend=LocalBackend(1))
    b = importance(rare, 3, BLOCK_SIZE, backend=LocalBackend(2))
    assert a == b


def test_demanding_targets_go_to_importance_sampling():
    assert plan(0.9973, FIXED_RUN).method == SEQUENTIAL_MC
    assert plan(0.9973, FIXED_RUN).max_samples == 28672  # 16 x 1756, in whole blocks
    assert plan(0.99, 10**6) == plan(0.99, 10**6 - 100)  # asked for more: allowed, whole blocks
    assert plan(0.99, 10**6).max_samples == BLOCK_SIZE * 489
    assert plan(CPK133, FIXED_RUN).method == IMPORTANCE
    # 1 - target = 1e-3 is plain Monte Carlo while 16 x samples_needed fits the cap
    assert SEQUENTIAL["multiple"] * samples_needed(0.999) <= SEQUENTIAL["cap"]
    assert plan(0.999, FIXED_RUN).method == SEQUENTIAL_MC
    assert plan(0.9995, FIXED_RUN).method == IMPORTANCE  # 16 x 9 500 would fit the cap
    assert plan(0.9989, FIXED_RUN, alpha=1e-9).method == IMPORTANCE  # beyond the cap
    assert plan(CPK133, 10**6).max_samples >= 10**6


@pytest.mark.parametrize("k_sigma, passes", [(4.6, True), (3.7, False)])
def test_a_63_ppm_target_by_importance_sampling(one_point, k_sigma, passes):
    """4.6 sigma: 4.2 ppm out, clearly below the 63 ppm allowed; 3.7 sigma: 216 ppm."""
    study = one_point(k_sigma, CPK133)
    v = verifier(study, seed=1)
    assert v.plan.method == IMPORTANCE
    trial = v.given([10.0], 1.0)
    assert trial.passed is passes and trial.decision == ("pass" if passes else "fail")
    est, truth = trial.simulation, out_rate(k_sigma)
    assert est.failure_ci[0] <= truth <= est.failure_ci[1]
    lo, hi = trial.interval
    assert (lo > CPK133) if passes else (hi < CPK133)
    # read at level 1 - alpha / looks (Bonferroni), wider than the reported 95 % interval
    wide = (hi - lo) / (est.failure_ci[1] - est.failure_ci[0])
    z = stats.norm.isf(SEQUENTIAL["alpha"] / (2 * RARE["looks"]))
    assert wide == pytest.approx(z / stats.norm.isf(0.025), rel=1e-9)
    # plain Monte Carlo would need 75 000 flawless machines before it could pass
    assert est.samples == RARE["samples"] < samples_needed(CPK133)


def test_a_63_ppm_design_at_the_target_is_not_passed(one_point):
    study = one_point(stats.norm.isf((1 - CPK133) / 2), CPK133)
    v = verifier(study, seed=2)
    trial = v.given([10.0], 1.0)
    assert trial.decision == "undecided" and not trial.passed
    assert trial.simulation.samples == v.plan.max_samples == RARE["samples"] * 16  # every look
    assert trial.interval[0] < CPK133 < trial.interval[1]


def test_the_final_verification_runs_on_a_fresh_seed(one_point):
    study = one_point(3.0, 0.99)
    v = verifier(study, seed=5)
    bisection, final = v.at_scale(1.0), v.given([10.0], 1.0)
    assert bisection.seed == 5 and final.seed == v.final_seed == derived_seed(5, 0) != 5
    assert [a.seed for a in v.attempts] == [5, v.final_seed]
    fresh = tolalloc.simulate(final.study, final.simulation.samples, seed=v.final_seed)
    assert final.simulation.within == fresh.within
    # its machines are none of the bisection's blocks
    u = np.random.default_rng(np.random.SeedSequence(v.final_seed, spawn_key=(0,))).random(4)
    for b in range(64):
        assert not np.array_equal(u, block_rng(5, b).random(4))
    assert derived_seed(5, 0) != derived_seed(5, 1) != derived_seed(6, 0)


def test_a_trial_still_takes_its_four_fields():
    trial = Trial(np.array([1.0]), None, None, True)
    assert trial.passed and trial.decision == "" and trial.seed is None


def _equal_weights(n, failures, weight):
    """A RareEstimate of n machines, ``failures`` of them failing with weight ``weight``:
    the weighted indicator's mean, its normal 95 % interval, and Kish's effective
    sample size, which for equal weights is the number of failures."""
    from tolalloc.analysis.rare import RareEstimate

    p = failures * weight / n
    se = np.sqrt((failures * weight**2 / n - p * p) / n)
    half = stats.norm.ppf(0.975) * se
    return RareEstimate(n, p, (p - half, p + half), float(failures))


class _Looks:
    """A stand-in for rare_failure_rate recording each look's size and seed."""

    def __init__(self, failures, weight):
        self.failures, self.weight, self.calls, self.backends = failures, weight, [], []

    def __call__(self, study, samples, seed, backend=None):
        self.calls.append((samples, seed))
        self.backends.append(backend)
        return _equal_weights(samples, self.failures[len(self.calls) - 1], self.weight)


def test_every_importance_look_runs_on_its_own_seed_and_the_looks_are_pooled(
    one_point, monkeypatch
):
    """Undecided looks (as many failures as allowed, at the target's rate): three looks of
    16 384, 49 152 and 196 608 new machines on derived_seed(seed, 1), (2), (3); the pooled
    estimate is the weighted mean over the 262 144 machines."""
    import tolalloc.analysis.verification as v

    study = one_point(3.0, CPK133)
    weight = (1 - CPK133) * 16384 / 40  # 40 failures a look at exactly 1 - target
    looks = _Looks([40, 120, 480], weight)
    monkeypatch.setattr(v, "rare_failure_rate", looks)
    backend, seen = LocalBackend(1), []
    pooled, decision, (lo, hi) = importance(
        study, 7, BLOCK_SIZE, progress=lambda *a: seen.append(a), backend=backend
    )
    assert decision == "undecided" and lo < CPK133 < hi
    assert seen == [(16384, 262144), (65536, 262144), (262144, 262144)]  # machines: done, most
    assert looks.backends == [backend] * 3
    assert looks.calls == [(16384, derived_seed(7, 1)), (49152, derived_seed(7, 2))] + [
        (196608, derived_seed(7, 3))
    ]
    assert len({seed for _, seed in looks.calls} | {7, derived_seed(7, 0)}) == 5
    assert pooled.samples == 262144 and pooled.effective_samples == pytest.approx(640)
    assert pooled.failure_rate == pytest.approx(640 * weight / 262144, rel=1e-12)
    se = np.sqrt((640 * weight**2 / 262144 - pooled.failure_rate**2) / 262144)
    z = stats.norm.isf(SEQUENTIAL["alpha"] / (2 * RARE["looks"]))
    assert 1 - hi == pytest.approx(pooled.failure_rate - z * se, rel=1e-9)
    assert 1 - lo == pytest.approx(pooled.failure_rate + z * se, rel=1e-9)
    assert pooled.failure_ci[1] - pooled.failure_rate == pytest.approx(1.959964 * se, rel=1e-6)


@pytest.mark.parametrize("weight, verdict, enough", [(1e-3, "pass", 10), (1.0, "fail", 11)])
def test_no_look_decides_before_ten_effective_failing_samples(
    one_point, monkeypatch, weight, verdict, enough
):
    """Nine failures would decide (far below the allowed rate with weight 1e-3, far above
    it with weight 1), but nine effective samples are too few: the next look decides.
    (Ten failures of weight 1 come back from the interval as 9.999999999 effective.)"""
    import tolalloc.analysis.verification as v

    study = one_point(3.0, CPK133)
    for first, looks_run in ((9, 2), (enough, 1)):
        looks = _Looks([first, 9, 9], weight)
        monkeypatch.setattr(v, "rare_failure_rate", looks)
        pooled, decision, interval = importance(study, 1, BLOCK_SIZE)
        assert decision == verdict and len(looks.calls) == looks_run
        assert pooled.effective_samples == pytest.approx(first + 9 * (looks_run - 1))
    looks = _Looks([3, 3, 3], weight)  # nine in all: never decided
    monkeypatch.setattr(v, "rare_failure_rate", looks)
    assert importance(study, 1, BLOCK_SIZE)[1] == "undecided" and len(looks.calls) == 3


def test_a_design_with_no_failing_sample_is_left_undecided(one_point, monkeypatch):
    """No failure in any look: the interval is (0, 0), which would pass, but there is no
    effective sample to read it from (every weight underflowed, or the design is that safe)."""
    import tolalloc.analysis.verification as v

    looks = _Looks([0, 0, 0], 1.0)
    monkeypatch.setattr(v, "rare_failure_rate", looks)
    pooled, decision, interval = importance(one_point(3.0, CPK133), 1, BLOCK_SIZE)
    assert decision == "undecided" and len(looks.calls) == 3
    assert pooled.effective_samples == 0.0 and pooled.failure_rate == 0.0
    assert interval == (1.0, 1.0) and pooled.failure_ci == (0.0, 0.0)
