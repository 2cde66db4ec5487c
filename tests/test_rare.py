"""Importance sampling for rare failures, against closed forms and plain Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TRANSLATION_SIGMA_PX, one_point_text
from scipy import stats

import tolalloc
from tolalloc.analysis.rare import proposal, rare_failure_rate
from tolalloc.errors import ParameterError


def one_point_study(write_study, paper_text, k_sigma):
    """One linear normal source at one point: P(out) = 2 Phi(-B / sigma) exactly."""
    return tolalloc.load_study(
        write_study(one_point_text(paper_text, k_sigma * TRANSLATION_SIGMA_PX))
    )


def test_interval_covers_63_ppm_at_its_level(write_study, paper_text):
    study = one_point_study(write_study, paper_text, 4.0)
    truth = 2 * stats.norm.sf(4.0)  # 63.3 ppm, Cpk 1.33
    runs = 120
    covered = sum(
        lo <= truth <= hi
        for lo, hi in (rare_failure_rate(study, 4096, seed=s).failure_ci for s in range(runs))
    )
    assert covered >= stats.binom.ppf(0.001, runs, 0.95)


def test_63_ppm_to_a_few_percent_from_16k_machines(write_study, paper_text):
    study = one_point_study(write_study, paper_text, 4.0)
    truth = 2 * stats.norm.sf(4.0)
    est = rare_failure_rate(study, 16384, seed=1)
    assert est.failure_ci[0] <= truth <= est.failure_ci[1]
    # plain Monte Carlo of 16 384 machines would see one failure about every other run
    assert (est.failure_ci[1] - est.failure_ci[0]) / truth < 0.1
    assert est.effective_samples > 1000


def test_the_two_design_points_are_the_plus_and_minus_budget(write_study, paper_text):
    study = one_point_study(write_study, paper_text, 4.0)
    q = proposal(study)
    assert q.weights[0] == pytest.approx(0.2) and q.weights.sum() == pytest.approx(1.0)
    shifts = sorted(float(s[0]) for s in q.shifts[1:3])
    assert shifts == pytest.approx([-4.0, 4.0], rel=1e-9)


def test_agrees_with_plain_monte_carlo_on_the_paper_machine(paper, write_study, paper_text):
    # Nonlinear, 132 points, rail profiles: a rate plain Monte Carlo can still measure.
    text = paper_text.replace("x_px = 2.0", "x_px = 3.2").replace("y_px = 2.0", "y_px = 3.6")
    study = tolalloc.load_study(write_study(text))
    plain = tolalloc.simulate(study, 40960, seed=2)
    p_mc = 1 - plain.yield_
    est = rare_failure_rate(study, 8192, seed=3)
    se_mc = np.sqrt(p_mc * (1 - p_mc) / plain.samples)
    se_is = (est.failure_ci[1] - est.failure_ci[0]) / (2 * 1.96)
    assert 1e-4 < p_mc < 0.05
    assert abs(est.failure_rate - p_mc) < 4 * np.hypot(se_mc, se_is)


def test_same_seed_same_bits_whatever_the_threads(write_study, paper_text):
    from tolalloc.analysis.backends import LocalBackend

    study = one_point_study(write_study, paper_text, 4.0)
    one = rare_failure_rate(study, 5000, seed=9, backend=LocalBackend(1))
    two = rare_failure_rate(study, 5000, seed=9, backend=LocalBackend(2))
    assert one == two


@pytest.mark.parametrize(
    "kw, name",
    [({"samples": 0}, "samples"), ({"defensive": 1.0}, "defensive"), ({"seed": -1}, "seed")],
)
def test_arguments_are_checked(paper, kw, name):
    with pytest.raises(ParameterError) as err:
        rare_failure_rate(paper, **kw)
    assert err.value.parameter == name
