"""Rail profiles, parts mutation testing found untested: the packed layout against
PackedRail's documented contract, the curvature bound against the true suprema of
the derivatives (dense grids of numpy.polynomial series and closed-form sines), and
extremes a naive quadratic formula or a wider interval would get wrong."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.polynomial import Legendre, Polynomial, legendre

from tolalloc.model.kernel_inputs import S_MARGIN, SERIES_BOUND
from tolalloc.model.kernels import series_and_curvature
from tolalloc.model.profiles import RailProfiles, power_series_range, scaled_legendre

LO, HI = -40.0, 160.0
SA = 2.0 / (HI - LO)  # ds / dq
RHO = SERIES_BOUND + S_MARGIN
GRID = np.linspace(-RHO, RHO, 40001)  # includes both ends, where the bounds are attained


def legendre_of(power):
    """Legendre coefficients (deg + 1, n) of power series given as rows (n, deg + 1)."""
    return np.array([legendre.poly2leg(p) for p in power]).T


def grid_sup(power, order):
    """sup over |s| <= rho of |d^order p / dq^order|, each p a power series, by a dense grid."""
    return np.array([np.abs(Polynomial(p).deriv(order)(GRID)).max() * SA**order for p in power])


def test_packed_layout_is_the_documented_contract():
    """Parts in order; a series' power coefficients, a sine's amplitude and phase, tables flat."""
    n = 3
    rng = np.random.default_rng(21)
    C1, C4 = rng.normal(size=(4, n)), rng.normal(size=(2, n))
    amplitude, phase = rng.uniform(1, 2, n), rng.uniform(0, 6, n)
    rail = RailProfiles(n, (LO, HI))
    rail.add_polynomial(1, C1)
    rail.add_periodic(0, amplitude, phase, 8.0)
    rail.add_table(5, [LO, 0.0, HI], [1.0, 2.0, 3.0])
    rail.add_polynomial(4, C4)
    rail.add_table(2, [LO, HI], [-1.0, 4.0])
    p = rail.packed()
    assert list(p.kinds) == [0, 1, 2, 0, 2] and list(p.components) == [1, 0, 5, 4, 2]
    assert list(p.coef_len) == [4, 2, 0, 2, 0] and list(p.coef_start) == [0, 4, 6, 6, 8]
    assert list(p.table_len) == [0, 0, 3, 0, 2] and list(p.table_start) == [0, 0, 0, 3, 3]
    np.testing.assert_array_equal(p.wavenumber, [0.0, 2.0 * np.pi / 8.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(p.table_x, [LO, 0.0, HI, LO, HI])
    np.testing.assert_array_equal(p.table_y, [1.0, 2.0, 3.0, -1.0, 4.0])
    assert p.coef.shape == (8, n) and p.coef.flags.c_contiguous
    power1 = np.array([legendre.leg2poly(C1[:, i]) for i in range(n)])
    power4 = np.array([legendre.leg2poly(C4[:, i]) for i in range(n)])
    np.testing.assert_allclose(p.coef[:4].T, power1, rtol=1e-13, atol=1e-15)
    np.testing.assert_array_equal(p.coef[4], amplitude)
    np.testing.assert_array_equal(p.coef[5], phase)
    np.testing.assert_allclose(p.coef[6:].T, power4, rtol=1e-13, atol=1e-15)
    assert series_and_curvature(p)[0].shape == (n, 6, 4)  # D = the highest degree, 3
    assert (p.s_scale, p.s_offset) == (SA, -(LO + HI) / (HI - LO))


def test_rail_of_constants_packs_empty_parts():
    n = 4
    rail = RailProfiles(n, (LO, HI))
    rail.add_constant(3, np.full(n, -2.0))
    p = rail.packed()
    assert p.coef.shape == (0, n) and p.table_x.shape == (0,) and p.table_y.shape == (0,)
    poly, curvature = series_and_curvature(p)
    assert p.kinds.shape == (0,) and poly.shape == (n, 6, 1)
    assert list(p.poly_degree) == [-1] * 6
    np.testing.assert_array_equal(poly, 0.0)
    np.testing.assert_array_equal(curvature, 0.0)  # nothing varies along the rail
    values = rail(np.zeros((n, 2)))
    assert len(values) == 6


def test_degree_zero_series_adds_its_constant_once():
    """A one-term series is a constant: merged with the component's constant, degree 0."""
    n = 2
    rail = RailProfiles(n, (LO, HI))
    rail.add_polynomial(2, np.array([[0.5, -0.25]]))
    rail.add_constant(2, np.array([1.0, -1.0]))
    rail.add_periodic(3, np.full(n, 1e-3), np.zeros(n), 10.0)  # a > 0: d0 counts
    p = rail.packed()
    poly, curvature = series_and_curvature(p)
    assert list(p.poly_degree) == [-1, -1, 0, -1, -1, -1]
    np.testing.assert_array_equal(poly[:, 2, 0], [1.5, -1.25])
    k = 2.0 * np.pi / 10.0
    a = 1e-3 * k * k + (1e-3 * k) ** 2
    np.testing.assert_allclose(curvature[:, 0], a, rtol=1e-14)
    np.testing.assert_allclose(curvature[:, 1], [1.5 * a + 2e-3 * k, 1.25 * a + 2e-3 * k])


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["same_sign", "alternating"])
def test_curvature_is_the_supremum_of_each_derivative(sign):
    """Coefficients of one sign, or alternating: each bound is attained at s = +-rho, so it
    equals a dense grid's maximum; sines have sup |A k^j|. Then a = e2 + e1^2 and
    b = d0 a + 2 e1 (d1 + 1) + d2, from the sums over delta (d) and eps (e) parts."""
    n = 3
    rng = np.random.default_rng(5 if sign > 0 else 6)
    signs = sign ** np.arange(5)
    P2 = rng.uniform(0.1, 1.0, (n, 5)) * signs  # delta z, degree 4
    P5 = rng.uniform(1e-5, 1e-4, (n, 3)) * signs[:3]  # eps z, degree 2
    P3 = -rng.uniform(1e-5, 1e-4, (n, 2))  # eps x, degree 1
    A0, A4 = rng.uniform(-1e-2, 1e-2, n), rng.uniform(-1e-4, 1e-4, n)
    const = rng.normal(size=(n, 6))
    const[:, 1] = -np.abs(const[:, 1])  # a negative constant counts by its size
    const[:, 2] = 0.5 * P2[:, 0]  # merged into the series, keeping its sign pattern
    rail = RailProfiles(n, (LO, HI))
    rail.add_polynomial(2, legendre_of(P2))
    rail.add_polynomial(5, legendre_of(P5))
    rail.add_polynomial(3, legendre_of(P3))
    rail.add_periodic(0, A0, rng.uniform(0, 6, n), 7.0)
    rail.add_periodic(4, A4, rng.uniform(0, 6, n), 13.0)
    for k in range(6):
        rail.add_constant(k, const[:, k])
    k0, k4 = 2.0 * np.pi / 7.0, 2.0 * np.pi / 13.0
    merged = P2.copy()
    merged[:, 0] += const[:, 2]
    d0 = np.abs(const[:, 0]) + np.abs(const[:, 1]) + grid_sup(merged, 0) + np.abs(A0)
    d1 = grid_sup(P2, 1) + np.abs(A0) * k0
    d2 = grid_sup(P2, 2) + np.abs(A0) * k0**2
    e1 = grid_sup(P5, 1) + grid_sup(P3, 1) + np.abs(A4) * k4
    e2 = grid_sup(P5, 2) + np.abs(A4) * k4**2
    a = e2 + e1 * e1
    b = d0 * a + 2.0 * e1 * (d1 + 1.0) + d2
    curvature = series_and_curvature(rail.packed())[1]
    np.testing.assert_allclose(curvature[:, 0], a, rtol=1e-12)
    np.testing.assert_allclose(curvature[:, 1], b, rtol=1e-12)


def test_curvature_bounds_the_true_second_derivative_of_a_series():
    """Only a delta series: a = 0 and b = sup |delta''| along the rail, from Legendre's own
    derivative (a second computation, not via power series)."""
    n = 2
    P = np.array([[0.3, 0.2, 0.5, 0.1], [-0.1, -0.4, -0.2, -0.3]])
    C = legendre_of(P)
    rail = RailProfiles(n, (LO, HI))
    rail.add_polynomial(0, C)
    curvature = series_and_curvature(rail.packed())[1]
    np.testing.assert_array_equal(curvature[:, 0], 0.0)
    want = [abs(Legendre(C[:, i]).deriv(2)(RHO)) * SA**2 for i in range(n)]
    np.testing.assert_allclose(curvature[:, 1], want, rtol=1e-13)


def test_any_table_makes_the_curvature_infinite():
    n = 2
    rail = RailProfiles(n, (LO, HI))
    rail.add_polynomial(1, np.ones((3, n)))
    rail.add_table(4, [LO, HI], [0.0, 1e-4])
    rail.add_periodic(0, np.ones(n), np.zeros(n), 5.0)
    curvature = series_and_curvature(rail.packed())[1]
    assert curvature.shape == (n, 2) and np.all(np.isinf(curvature))


def test_tiny_leading_term_keeps_the_small_stationary_point():
    """p = -s/2 + s^2/2 + 1e-17 s^3 / 3: minimum -1/8 at s = 1/2. The naive quadratic
    formula loses that root to cancellation (1 - sqrt(1 + 2e-17) = 0)."""
    for scale in (1.0, -3.0):
        c = scale * np.array([[0.0], [-0.5], [0.5], [1e-17 / 3.0]])
        low, high = power_series_range(c)
        want = sorted([scale * -0.125, scale * 1.0])  # p(1/2) and p(-1) = 1
        assert (low[0], high[0]) == (pytest.approx(want[0], rel=1e-15), pytest.approx(want[1]))


def test_range_is_over_minus_one_to_one_only():
    """Stationary points outside [-1, 1] and the wider interval do not count."""
    # p = s^3 - 12 s: stationary at +-2, outside; on [-1, 1] monotone, from 11 to -11
    low, high = power_series_range(np.array([[0.0], [-12.0], [0.0], [1.0]]))
    assert (low[0], high[0]) == (-11.0, 11.0)
    # degree 5 (companion path): p = s^5 - 80 s, stationary at +-2
    low, high = power_series_range(np.array([0.0, -80.0, 0.0, 0.0, 0.0, 1.0])[:, None])
    assert (low[0], high[0]) == (-79.0, 79.0)


def test_scaled_curve_hits_both_ends_of_its_band_on_a_dense_grid():
    """The drawn fraction is the span exactly: max - min = 2 amplitude, centred."""
    rng = np.random.default_rng(17)
    s = np.linspace(-1.0, 1.0, 200001)
    for degree in (1, 2, 3, 4, 7):
        shape, amplitude = rng.uniform(-1, 1, (degree, 20)), rng.uniform(0.1, 1, 20)
        values = legendre.legval(s, scaled_legendre(shape, amplitude, 2.5))
        np.testing.assert_allclose(
            values.max(axis=1) - values.min(axis=1), 2 * amplitude, rtol=1e-6
        )
        np.testing.assert_allclose(values.max(axis=1) + values.min(axis=1), 5.0, atol=1e-6)
