"""Each source's actual mean and spread (analysis.moments) against scipy
distributions built here from the README's semantics, and against the draws
the sampler makes; the measured rail tables' first-order shift against a hand
computation and against the exact model."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from tolalloc.analysis.moments import (
    frozen_distribution,
    mean_and_std,
    rail_table_shift_px,
    scan_positions,
    source_bands,
)
from tolalloc.analysis.sampling import InputSpace
from tolalloc.study.types import Tolerance

ARCSEC = np.pi / 648000
N = 2**18


def truncnormal(lo, hi, mean, sigma):
    return stats.truncnorm((lo - mean) / sigma, (hi - mean) / sigma, loc=mean, scale=sigma)


# The README's semantics: ``shift`` moves the process; only truncnormal is cut at the band.
KINDS = {
    "normal": ("{ band = 10 }", stats.norm(0, 10 / 3)),
    "normal_shifted": ("{ band = [-10, 25], shift = 2 }", stats.norm(9.5, 17.5 / 3)),
    "uniform_shifted": (
        '{ band = [-10, 25], shift = 2, distribution = "uniform" }',
        stats.uniform(-8, 35),
    ),
    "triangular_shifted": (
        '{ band = [-10, 25], shift = -3, distribution = "triangular" }',
        stats.triang(0.5, loc=-13, scale=35),
    ),
    "truncnormal": ('{ band = 10, distribution = "truncnormal" }', truncnormal(-10, 10, 0, 10 / 3)),
    "truncnormal_shifted": (
        '{ band = [-10, 25], shift = 2, distribution = "truncnormal" }',
        truncnormal(-10, 25, 9.5, 17.5 / 3),
    ),
    "truncnormal_fraction": (
        '{ band = 10, shift_fraction = 0.6, distribution = "truncnormal", coverage = 2 }',
        truncnormal(-10, 10, 6, 5),
    ),
}


def draws(study, name, n=N, seed=0):
    """The sampler's values of source ``name`` (drawing units) for ``n`` machines."""
    space = InputSpace(study)
    machines = space.map(np.random.default_rng(seed).random((n, space.dimension)))
    i = study.sources.index(name)
    return machines.errors[:, i] / study.scale[i]


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_moments_are_scipys_and_the_sampler_draws_them(with_tolerances, kind):
    entry, reference = KINDS[kind]
    study = with_tolerances(f"delta12x = {entry}\n")
    bands = source_bands(study)
    i = study.sources.index("delta12x")
    assert bands.mean[i] == pytest.approx(reference.mean(), rel=1e-12, abs=1e-12)
    assert bands.sigma[i] == pytest.approx(reference.std(), rel=1e-12)
    assert bands.half[i] == pytest.approx(study.tolerances["delta12x"].half_width)
    v = draws(study, "delta12x")
    sd = reference.std()
    kurtosis = float(reference.stats(moments="k"))
    assert abs(v.mean() - reference.mean()) < 5 * sd / np.sqrt(N)
    assert abs(v.std() - sd) < 5 * sd * np.sqrt((kurtosis + 2) / (4 * N))
    others = np.delete(np.arange(len(study.sources)), i)
    assert not bands.mean[others].any() and not bands.sigma[others].any()


def test_shifted_truncnormal_mean_is_not_the_stated_one(with_tolerances):
    """The case of the issue: the cut pulls the mean back towards the band's centre."""
    study = with_tolerances('delta12x = { band = 10, shift = 8, distribution = "truncnormal" }\n')
    i = study.sources.index("delta12x")
    bands = source_bands(study)
    assert study.tolerances["delta12x"].process_mean == 8
    a, b = (-10 - 8) / (10 / 3), (10 - 8) / (10 / 3)  # closed form of the truncated mean
    closed = 8 + 10 / 3 * (stats.norm.pdf(a) - stats.norm.pdf(b)) / (
        stats.norm.cdf(b) - stats.norm.cdf(a)
    )
    assert bands.mean[i] == pytest.approx(closed, rel=1e-12) and bands.mean[i] < 7
    assert bands.centre[i] == 0.0  # its worst case is the band itself
    v = draws(study, "delta12x")
    assert v.min() >= -10 and v.max() <= 10
    assert abs(v.mean() - closed) < 5 * bands.sigma[i] / np.sqrt(N)


def test_fixed_value_and_unnamed_sources(with_tolerances):
    study = with_tolerances("delta12x = { value = 7.0 }\n")
    i = study.sources.index("delta12x")
    bands = source_bands(study)
    assert (bands.mean[i], bands.half[i], bands.sigma[i], bands.centre[i]) == (7.0, 0, 0, 7.0)
    assert study.tolerances["delta12x"].value == 7.0 and not study.tolerances["delta12x"].random
    np.testing.assert_array_equal(draws(study, "delta12x", n=8), 7.0)


def test_table_random_part_is_its_distribution(with_tolerances, tmp_path):
    (tmp_path / "zero.csv").write_text("position_mm,value\n-200,0\n200,0\n")
    study = with_tolerances(
        'eps23sx = { profile = "table", table = "zero.csv", band = [-2, 6], '
        'distribution = "uniform" }\n'
    )
    i = study.sources.index("eps23sx")
    bands = source_bands(study)
    assert (bands.mean[i], bands.half[i]) == pytest.approx((2.0, 4.0))
    assert bands.sigma[i] == pytest.approx(8 / np.sqrt(12), rel=1e-12)


def test_periodic_spread_is_that_of_a_uniform_amplitude_sine(with_tolerances):
    """Independent Monte Carlo of A sin(phi), A ~ U(0, t), phi ~ U(0, 2 pi)."""
    study = with_tolerances('delta23sx = { band = 5, profile = "periodic", period_mm = 10.0 }\n')
    tol = study.tolerances["delta23sx"]
    rng = np.random.default_rng(7)
    n = 10**6
    independent = np.std(5 * rng.random(n) * np.sin(2 * np.pi * rng.random(n)))
    mean, sd = mean_and_std(tol)
    assert mean == 0.0
    assert sd == pytest.approx(independent, rel=0.005)  # sqrt(3) instead of sqrt(6): 41 %
    # ... and the profile the sampler draws has that spread at any rail position.
    space = InputSpace(study)
    machines = space.map(rng.random((N, space.dimension)))
    values = machines.rail(np.full((N, 1), 12.3))[0][:, 0] / study.scale[0]
    assert values.std() == pytest.approx(sd, rel=0.01)


def test_scan_positions_of_the_paper_machine(paper):
    """On the paper's machine the point at object x is scanned at q = -x."""
    np.testing.assert_allclose(scan_positions(paper), -paper.field_mm[:, 0], atol=1e-9)


def ramp(tmp_path, name, a, b):
    q = np.array([-150.0, -20.0, 150.0])
    rows = "".join(f"{p},{a + b * p}\n" for p in q)
    (tmp_path / name).write_text("position_mm,value\n" + rows)


def test_table_shift_is_the_hand_computed_sum(with_tolerances, tmp_path):
    """delta23sx e1(q) = a1 + b1 q (um) and eps23sz e2(q) = a2 + b2 q (arcsec): the
    x shift of the point (x, y), scanned at q = -x, is (e1 - y e2) / scan pitch
    (Table 2: d x / d delta23sx = 1, d x / d eps23sz = -y)."""
    ramp(tmp_path, "e1.csv", 2.0, 0.05)
    ramp(tmp_path, "e2.csv", -3.0, 0.02)
    study = with_tolerances(
        'delta23sx = { profile = "table", table = "e1.csv" }\n'
        'eps23sz = { profile = "table", table = "e2.csv", band = 1 }\n'
        "delta12x = 1\n"
    )
    x, y = study.field_mm.T
    e1, e2 = 2.0 + 0.05 * -x, -3.0 + 0.02 * -x
    expected_x = (e1 * 1e-3 - y * e2 * ARCSEC) / 0.0304
    shift = rail_table_shift_px(study)
    np.testing.assert_allclose(shift[0], expected_x, rtol=1e-9, atol=1e-12)
    f, k1, L = 72.0, 8.64e-3, 385.0  # Table 3: d y / d eps23sz = -D a x
    D, a = 1 + 3 * k1 * (y / (f - L)) ** 2, f / (L - f)
    expected_y = -D * a * x * e2 * ARCSEC / 0.007
    np.testing.assert_allclose(shift[1], expected_y, rtol=1e-9, atol=1e-12)


def test_table_shift_is_the_exact_models_first_order(paper, with_tolerances, tmp_path):
    """All six rail sources as small measured tables: the exact model of that one
    machine (Newton crossing) agrees with the shift to second order."""
    rail = paper.chain.rail_joint.sources
    body = ""
    for k, name in enumerate(rail):
        ramp(tmp_path, f"{name}.csv", 0.5 + 0.1 * k, 0.004 * (k - 2))
        body += f'{name} = {{ profile = "table", table = "{name}.csv" }}\n'
    study = with_tolerances(body)
    machines = InputSpace(study).map(np.zeros((1, 0)))
    ex, ey = study.model.image_error(machines.errors, study.field_mm, machines.rail)
    exact = np.stack([ex[0] / 0.0304, ey[0] / 0.007])
    shift = rail_table_shift_px(study)
    assert np.abs(shift).max() > 0.04
    np.testing.assert_allclose(shift, exact, rtol=0, atol=1e-4 * np.abs(shift).max())


def test_polynomial_spread_is_the_bound_its_extremes_reach(with_tolerances):
    """A polynomial's value never strays from the centre by more than its amplitude
    A ~ U(0, t), which its extremes reach: sqrt(E[max_q (v - c)^2]) = t / sqrt(3)."""
    study = with_tolerances('delta23sy = { band = [-1, 5], profile = "polynomial", degree = 3 }\n')
    tol = study.tolerances["delta23sy"]
    mean, bound = mean_and_std(tol)
    assert mean == 2.0
    space = InputSpace(study)
    n = 8000
    machines = space.map(np.random.default_rng(3).random((n, space.dimension)))
    qs = np.broadcast_to(np.linspace(-150.0, 150.0, 401), (n, 401))
    i = study.sources.index("delta23sy")
    v = machines.rail(qs)[1] / study.scale[i] - 2.0
    reach = np.sqrt(np.mean(np.abs(v).max(axis=1) ** 2))
    assert bound == pytest.approx(3 / np.sqrt(3), rel=1e-12)
    assert reach == pytest.approx(bound, rel=0.02)
    assert np.all(v.std(axis=0) <= bound)


# Tolerances that share all but one parameter: a cache keyed on too little would
# hand one of them the other's moments. Zeros of either sign and ints against
# floats are different keys too (the numbers could differ in the sign of a zero).
NEIGHBOURS = [
    Tolerance("delta12x", -10.0, 10.0, "truncnormal"),
    Tolerance("delta12x", -10.0, 10.0, "truncnormal", shift=2.0),
    Tolerance("delta12x", -10.0, 10.0, "truncnormal", coverage=2.0),
    Tolerance("delta12x", -10.0, 12.0, "truncnormal"),
    Tolerance("delta12x", -12.0, 10.0, "truncnormal"),
    Tolerance("delta12x", -10.0, 10.0, "normal"),
    Tolerance("delta12x", -10.0, 10.0, "normal", shift=-3.0),
    Tolerance("delta12x", -10.0, 10.0, "uniform"),
    Tolerance("delta12x", -10.0, 10.0, "uniform", shift=1.0),
    Tolerance("delta12x", -10, 10, "uniform"),
    Tolerance("delta12x", -10.0, 10.0, "triangular"),
    Tolerance("delta12x", -10.0, 10.0, "triangular", shift=-0.0),
    Tolerance("delta12x", -0.0, 4.0, "uniform", shift=0.0),
    Tolerance("delta12x", 0.0, 4.0, "uniform", shift=-0.0),
]


def scipy_fresh(tol):
    """The README's semantics, frozen anew on every call."""
    lo, hi, s = tol.lower, tol.upper, tol.shift
    if tol.distribution == "uniform":
        return stats.uniform(loc=lo + s, scale=hi - lo)
    if tol.distribution == "triangular":
        return stats.triang(0.5, loc=lo + s, scale=hi - lo)
    mean, sigma = 0.5 * (lo + hi) + s, 0.5 * (hi - lo) / tol.coverage
    if tol.distribution == "normal":
        return stats.norm(mean, sigma)
    return truncnormal(lo, hi, mean, sigma)


def bits(values):
    return np.asarray(values, dtype=float).view(np.uint64).tolist()


@pytest.mark.parametrize("rounds", [1, 2])
def test_cached_moments_are_freshly_frozen_scipys_bit_for_bit(rounds):
    """In any order, twice over (the second round from the cache): scipy's numbers exactly."""
    for _ in range(rounds):
        for tol in NEIGHBOURS[::-1] + NEIGHBOURS:
            reference = scipy_fresh(tol)
            assert bits(mean_and_std(tol)) == bits([reference.mean(), reference.std()]), tol
            u = np.array([1e-9, 0.25, 0.5, 0.9, 1 - 1e-9])
            assert bits(frozen_distribution(tol).ppf(u)) == bits(reference.ppf(u)), tol
