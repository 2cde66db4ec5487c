"""The sampler's map from unit samples to machines, checked value by value against
scipy's inverse CDFs and hand-written profile formulas (the README's semantics,
built here), and its draws against scipy by Kolmogorov-Smirnov. Written to kill
the mutants of analysis/sampling.py that the distribution-level tests let live."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from test_moments import KINDS as MOMENT_KINDS
from test_moments import truncnormal

import tolalloc
from tolalloc.analysis.sampling import InputSpace, space_for
from tolalloc.study.types import Tolerance

ARCSEC = np.pi / 648000
TINY = 2.0**-53  # numpy's random() returns multiples of this: its smallest nonzero draw


# test_moments' kinds (shift moves the process; only truncnormal is cut), and two more:
# a bare number as the entry, and a shifted truncnormal at coverage 2.
KINDS = MOMENT_KINDS | {
    "normal_number": ("10", stats.norm(0, 10 / 3)),
    "truncnormal_coverage2": (
        '{ band = 10, shift = 6, distribution = "truncnormal", coverage = 2 }',
        truncnormal(-10, 10, 6, 5),
    ),
}


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_every_kind_is_scipys_inverse_cdf_and_passes_ks(with_tolerances, kind):
    """u -> ppf(u) exactly (ends clipped to numpy's smallest step), and 2^16 draws
    from a fixed seed pass Kolmogorov-Smirnov against the scipy distribution."""
    entry, ref = KINDS[kind]
    study = with_tolerances(f"delta12x = {entry}\n")
    space = InputSpace(study)
    i = study.sources.index("delta12x")
    u = np.array([0.0, TINY, 0.01, 0.3, 0.5, 0.77, 0.999, 1.0])[:, None]
    got = space.map(u).errors[:, i] / 1e-3
    expected = ref.ppf(np.clip(u[:, 0], TINY, 1 - TINY))
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)
    assert np.all(np.isfinite(got))
    v = space.map(np.random.default_rng(20261213).random((2**16, 1))).errors[:, i] / 1e-3
    assert stats.kstest(v, ref.cdf).pvalue > 1e-3


def test_truncnormal_sample_is_not_a_plain_normals(with_tolerances):
    """2^18 truncated-normal draws: none outside the band, where a plain normal of the
    same parameters puts 0.27 % (about 700 draws)."""
    study = with_tolerances('delta12x = { band = 10, distribution = "truncnormal" }\n')
    space = InputSpace(study)
    v = space.map(np.random.default_rng(4).random((2**18, 1))).errors[:, 0] / 1e-3
    assert np.abs(v).max() <= 10.0
    assert stats.kstest(v, truncnormal(-10, 10, 0, 10 / 3).cdf).pvalue > 1e-3


MIXED = (
    "delta12x = 10\n"
    'delta12y = { band = [-2, 6], distribution = "uniform" }\n'
    "eps12y = { value = 3 }\n"
    'delta23sx = { band = [-1, 5], profile = "periodic", period_mm = 10.0 }\n'
    'delta23sy = { band = [-1, 5], profile = "polynomial", degree = 3 }\n'
    "delta23sz = { value = 4 }\n"
    'eps23sx = { profile = "table", table = "ramp.csv", band = [-2, 6], '
    'distribution = "uniform" }\n'
    'eps34x = { band = 8, distribution = "triangular" }\n'
)
# delta12x, delta12y, delta23sx.amplitude/.phase, delta23sy.amplitude/.c1/.c2/.c3, eps23sx, eps34x
U = np.array(
    [
        [0.10, 0.25, 0.30, 0.125, 0.80, 0.90, 0.20, 0.60, 0.75, 0.40],
        [0.95, 0.50, 0.70, 0.600, 0.35, 0.15, 0.65, 0.30, 0.05, 0.85],
    ]
)


@pytest.fixture
def mixed(with_tolerances, tmp_path):
    (tmp_path / "ramp.csv").write_text("position_mm,value\n-150,1\n0,3\n150,-2\n")
    return with_tolerances(MIXED)


def test_mixed_inputs_are_named_and_mapped_column_by_column(mixed):
    space = InputSpace(mixed)
    assert space.names == [
        "delta12x",
        "delta12y",
        "delta23sx.amplitude",
        "delta23sx.phase",
        "delta23sy.amplitude",
        "delta23sy.c1",
        "delta23sy.c2",
        "delta23sy.c3",
        "eps23sx",
        "eps34x",
    ]
    assert space.groups == ["delta12x", "delta12y"] + ["delta23sx"] * 2 + ["delta23sy"] * 4 + [
        "eps23sx",
        "eps34x",
    ]
    assert space.dimension == 10 and space.varies_along_rail
    m = space.map(U)
    S = mixed.sources
    err = m.errors
    assert err.shape == (2, len(S))
    np.testing.assert_allclose(
        err[:, S.index("delta12x")], stats.norm(0, 10 / 3).ppf(U[:, 0]) * 1e-3
    )
    np.testing.assert_allclose(err[:, S.index("delta12y")], (-2 + 8 * U[:, 1]) * 1e-3)
    np.testing.assert_allclose(err[:, S.index("eps12y")], 3 * ARCSEC)
    tri = stats.triang(0.5, loc=-8, scale=16).ppf(U[:, 9])
    np.testing.assert_allclose(err[:, S.index("eps34x")], tri * ARCSEC)
    rail_names = mixed.chain.rail_joint.sources
    assert not err[:, [S.index(n) for n in rail_names]].any()  # rail sources go to the rail
    others = set(S) - {"delta12x", "delta12y", "eps12y", "eps34x"}
    assert not err[:, [S.index(n) for n in others]].any()


def test_periodic_and_fixed_and_table_rail_values_by_hand(mixed):
    m = InputSpace(mixed).map(U)
    q = np.array([[-150.0, -37.0, 3.7, 150.0]] * 2)
    rail = m.rail(q)
    # delta23sx: centre 2 + t A sin(2 pi q / P + 2 pi u_phase), t = 3 um
    periodic = 2 + 3 * U[:, 2:3] * np.sin(2 * np.pi * q / 10.0 + 2 * np.pi * U[:, 3:4])
    np.testing.assert_allclose(rail[0], periodic * 1e-3, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(rail[2], 4e-3, rtol=1e-12)  # delta23sz = { value = 4 }
    table = np.interp(q, [-150, 0, 150], [1, 3, -2]) + (-2 + 8 * U[:, 8:9])
    np.testing.assert_allclose(rail[3], table * ARCSEC, rtol=1e-12, atol=1e-18)
    assert not rail[4].any() and not rail[5].any()


def test_polynomial_rail_value_has_the_drawn_shape_and_span(mixed):
    """delta23sy: a cubic over the travel whose Legendre coefficients are a positive
    multiple of 2 u - 1, spanning exactly centre +- t u_amplitude (t = 3 um, centre 2)."""
    m = InputSpace(mixed).map(U)
    s = np.linspace(-1.0, 1.0, 200_001)
    v = m.rail(np.broadcast_to(150.0 * s, (2, len(s))))[1] / 1e-3
    for row in range(2):
        coef = np.polynomial.legendre.legfit(s, v[row], 3)
        shape = 2 * U[row, 5:8] - 1
        gain = coef[1:] / shape
        np.testing.assert_allclose(gain, gain.mean(), rtol=1e-8)
        assert gain.mean() > 0
        top, bottom = v[row].max(), v[row].min()
        assert (top - bottom) / 2 == pytest.approx(3 * U[row, 4], rel=1e-6)
        assert (top + bottom) / 2 == pytest.approx(2.0, abs=1e-6)


def test_a_fixed_rail_value_without_profiles_is_a_constant_error(with_tolerances):
    study = with_tolerances("delta23sz = { value = 4 }\ndelta12x = 10\n")
    space = InputSpace(study)
    assert not space.varies_along_rail and space.names == ["delta12x"]
    m = space.map(np.array([[0.5], [0.9]]))
    assert m.rail is None
    np.testing.assert_allclose(m.errors[:, study.sources.index("delta23sz")], 4e-3)


def test_space_for_builds_one_space_per_study(with_tolerances):
    a = with_tolerances("delta12x = 10\n")
    b = tolalloc.load_study(a.path)
    sa = space_for(a)
    assert isinstance(sa, InputSpace) and sa.study is a and sa.names == ["delta12x"]
    assert space_for(a) is sa
    sb = space_for(b)
    assert sb is not sa and sb.study is b and space_for(b) is sb


def test_a_band_collapsed_to_a_point_is_a_fixed_value(with_tolerances):
    """Through the API a band may collapse (lower == upper) with any distribution: it
    has no random part, so the sampler maps it to that value and freezes no
    distribution of zero spread (a truncated normal's would divide by zero)."""
    study = with_tolerances("delta12x = 10\n")
    study.tolerances["delta12y"] = Tolerance("delta12y", 2.5, 2.5, "truncnormal")
    space = InputSpace(study)
    assert space.names == ["delta12x"]
    m = space.map(np.array([[0.5], [0.9]]))
    np.testing.assert_allclose(m.errors[:, study.sources.index("delta12y")], 2.5e-3)
