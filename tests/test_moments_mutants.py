"""Moments of analysis/moments.py that the distribution-level tests let a mutant
change: a polynomial profile's spread whatever distribution its Tolerance
carries, and the frozen-distribution cache's promise (one object per set of
parameters; zeros keep their sign). Expectations are scipy's, frozen anew here."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from tolalloc.analysis.moments import frozen_distribution, mean_and_std
from tolalloc.analysis.sampling import InputSpace
from tolalloc.study.types import Tolerance


@pytest.mark.parametrize("distribution", ["normal", "truncnormal", "triangular", "uniform"])
def test_polynomial_spread_ignores_the_distribution_field(distribution, with_tolerances):
    """The sampler draws a polynomial's amplitude A ~ U(0, t) whatever the Tolerance's
    ``distribution`` says (the loader always writes "uniform"), so its spread bound is
    t / sqrt(3) for every one of them; a normal's t / 3 would be 42 % low."""
    tol = Tolerance(
        "delta23sy", -1.0, 5.0, distribution, coverage=3.0, profile="polynomial", degree=3
    )
    mean, sd = mean_and_std(tol)
    assert mean == 2.0
    assert sd == pytest.approx(3.0 / np.sqrt(3.0), rel=1e-12)
    # The sampler indeed ignores the field: same draws as the loaded (uniform) study's.
    study = with_tolerances('delta23sy = { band = [-1, 5], profile = "polynomial", degree = 3 }\n')
    loaded = study.tolerances["delta23sy"]
    study.tolerances["delta23sy"] = tol
    u = np.random.default_rng(1).random((16, 4))
    q = np.broadcast_to(np.linspace(-150.0, 150.0, 7), (16, 7))
    mine = InputSpace(study).map(u).rail(q)[1]
    study.tolerances["delta23sy"] = loaded
    np.testing.assert_array_equal(mine, InputSpace(study).map(u).rail(q)[1])


@pytest.mark.parametrize("distribution", ["uniform", "triangular"])
def test_uniform_and_triangular_share_one_frozen_object_across_coverages(distribution):
    """``coverage`` is no parameter of a uniform or triangular distribution: the cache
    hands the same frozen object (a millisecond each to freeze) for every coverage,
    and it is scipy's distribution of the band moved by the shift."""
    tols = [
        Tolerance("delta12x", -7.25, 11.5, distribution, coverage=c, shift=0.75)
        for c in (3.0, 2.0, 1.5)
    ]
    first = frozen_distribution(tols[0])
    assert all(frozen_distribution(t) is first for t in tols[1:])
    ref = (
        stats.uniform(loc=-6.5, scale=18.75)
        if distribution == "uniform"
        else stats.triang(0.5, loc=-6.5, scale=18.75)
    )
    u = np.array([1e-6, 0.2, 0.5, 0.93])
    np.testing.assert_allclose(first.ppf(u), ref.ppf(u), rtol=1e-14)
    assert mean_and_std(tols[2]) == pytest.approx((ref.mean(), ref.std()), rel=1e-14)


def test_zero_signs_are_kept_apart_by_the_cache():
    """Band [+-0, 4.375] shifted by -0.0: scipy's loc is 0.0 + -0.0 = +0.0 for one and
    -0.0 + -0.0 = -0.0 for the other; each frozen object carries its own."""
    plus = Tolerance("delta12x", 0.0, 4.375, "uniform", shift=-0.0)
    minus = Tolerance("delta12x", -0.0, 4.375, "uniform", shift=-0.0)
    for tol in (plus, minus, plus):
        expected = stats.uniform(loc=tol.lower + tol.shift, scale=4.375).kwds["loc"]
        got = frozen_distribution(tol).kwds["loc"]
        assert np.signbit(got) == np.signbit(expected), tol
    assert np.signbit(frozen_distribution(minus).kwds["loc"])
