"""The sampler's draws against scipy distributions built here: tests with the
power to tell a truncated normal from a plain one, and the support each
distribution has under a mean shift (README: the shift moves the process)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from tolalloc.analysis.moments import standard_deviation
from tolalloc.analysis.sampling import InputSpace

N = 2**20


def draws(study, name, n=N, seed=0):
    space = InputSpace(study)
    machines = space.map(np.random.default_rng(seed).random((n, space.dimension)))
    i = study.sources.index(name)
    return machines.errors[:, i] / study.scale[i]


def test_truncated_normal_is_not_a_plain_normal(with_tolerances):
    """The two differ by 1.3 % in spread (coverage 3) and by 0.27 % of draws outside
    the band; with 2^20 draws the spread is known to 0.07 % (one standard error)."""
    study = with_tolerances('delta12x = { band = 10, distribution = "truncnormal" }\n')
    v = draws(study, "delta12x")
    assert v.min() >= -10.0 and v.max() <= 10.0
    truncated = stats.truncnorm(-3, 3, scale=10 / 3).std()
    assert v.std() == pytest.approx(truncated, rel=0.003)
    assert standard_deviation(study.tolerances["delta12x"]) == pytest.approx(truncated, rel=1e-12)
    # Kolmogorov-Smirnov against the truncated normal: the sample is one.
    assert stats.kstest(v[:200_000], stats.truncnorm(-3, 3, scale=10 / 3).cdf).pvalue > 1e-4


def test_plain_normal_leaves_its_band(with_tolerances):
    study = with_tolerances("delta12x = 10\n")
    outside = np.mean(np.abs(draws(study, "delta12x")) > 10.0)
    expected = 2 * stats.norm.sf(3)  # 0.27 %
    assert outside == pytest.approx(expected, abs=5 * np.sqrt(expected / N))


@pytest.mark.parametrize(
    "distribution, support",
    [("uniform", (-8, 27)), ("triangular", (-8, 27)), ("truncnormal", (-10, 25))],
)
def test_shift_moves_the_process_and_only_truncnormal_is_cut(
    with_tolerances, distribution, support
):
    """Band [-10, 25], shift +2: uniform and triangular move whole (5.7 % and 0.7 % of
    parts leave the band, as a drifted process makes them); truncnormal stays in it."""
    body = f'delta12x = {{ band = [-10, 25], shift = 2, distribution = "{distribution}" }}\n'
    v = draws(with_tolerances(body), "delta12x", n=2**17)
    lo, hi = support
    assert v.min() >= lo and v.max() <= hi
    assert v.min() < lo + 0.5 and v.max() > hi - 0.5  # the support is reached


def test_unit_samples_at_the_ends_stay_finite(with_tolerances):
    """A generator may return exactly 0; 1 is the supremum: both map to finite values,
    a bounded distribution's to its support's ends."""
    study = with_tolerances(
        'delta12x = 10\ndelta12y = { band = [-2, 6], distribution = "uniform" }\n'
    )
    space = InputSpace(study)
    ends = space.map(np.array([[0.0, 0.0], [1.0, 1.0]])).errors / study.scale
    assert np.all(np.isfinite(ends))
    np.testing.assert_allclose(ends[:, 1], [-2.0, 6.0], atol=1e-9)
    assert ends[0, 0] < -25 and ends[1, 0] > 25  # normal: 8 sigma out


def test_input_names_and_groups_follow_the_readme(with_tolerances):
    """One input per random constant, a profile's coefficients grouped under its source,
    a fixed value none."""
    study = with_tolerances(
        "delta12x = 10\neps12y = { value = 3 }\n"
        'delta23sx = { band = 5, profile = "periodic", period_mm = 10.0 }\n'
        'delta23sy = { band = 3, profile = "polynomial", degree = 2 }\n'
    )
    space = InputSpace(study)
    assert space.names == [
        "delta12x",
        "delta23sx.amplitude",
        "delta23sx.phase",
        "delta23sy.amplitude",
        "delta23sy.c1",
        "delta23sy.c2",
    ]
    assert space.groups == ["delta12x"] + ["delta23sx"] * 2 + ["delta23sy"] * 3
    assert space.dimension == 6 and space.varies_along_rail


def test_polynomial_profile_has_its_degree_and_no_bias(with_tolerances):
    """Each machine's curve is a cubic (not less), and the sign-symmetric random shape
    leaves the value at any rail position centred on the band's centre."""
    study = with_tolerances(
        'delta23sy = { band = [-1, 5], profile = "polynomial", degree = 3 }\neps34x = 10\n'
    )
    space = InputSpace(study)
    n = 4000
    machines = space.map(np.random.default_rng(5).random((n, space.dimension)))
    s = np.linspace(-1.0, 1.0, 41)
    i = study.sources.index("delta23sy")
    v = machines.rail(np.broadcast_to(150.0 * s, (n, 41)))[1] / study.scale[i]
    residual = [np.polynomial.legendre.legfit(s, v.T, d, full=True)[1][0] for d in (2, 3)]
    assert np.all(residual[1] < 1e-18 * 41) and np.all(residual[0] > 1e-12)
    end = v[:, -1] - 2.0
    assert abs(end.mean()) < 5 * end.std() / np.sqrt(n)


def test_periodic_profile_on_an_asymmetric_band(with_tolerances):
    """Band [-1, 5]: A sin(2 pi q / P + phi) about the centre 2, on its own component,
    its phase independent of the other sources' values."""
    study = with_tolerances(
        'delta12x = 10\ndelta23sx = { band = [-1, 5], profile = "periodic", period_mm = 10.0 }\n'
    )
    space = InputSpace(study)
    n = 2**16
    machines = space.map(np.random.default_rng(9).random((n, space.dimension)))
    i = study.sources.index("delta23sx")
    rail = machines.rail(np.full((n, 1), 3.7))
    v = rail[0][:, 0] / study.scale[i]
    sd = 3 / np.sqrt(6)
    assert abs(v.mean() - 2.0) < 5 * sd / np.sqrt(n) and v.min() >= -1 and v.max() <= 5
    assert all(np.all(c == 0) for c in rail[1:])
    static = machines.errors[:, study.sources.index("delta12x")]
    assert abs(np.corrcoef(static, v)[0, 1]) < 5 / np.sqrt(n)
