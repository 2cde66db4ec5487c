"""Rail profiles: polynomial curves span exactly their drawn amplitude and never
leave it, against closed forms, per-curve numpy.polynomial roots and dense grids."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.polynomial import Legendre, Polynomial, chebyshev, legendre

from tolalloc import load_study
from tolalloc.model.kernels import series_and_curvature
from tolalloc.model.profiles import power_series_range, scaled_legendre
from tolalloc.model.resolution import periodic_resolution_warnings, phase_gap


def random_shapes(seed, degree, n):
    """Shapes and amplitudes as sampling draws them: uniform coefficients and fractions."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (degree, n)), rng.uniform(0, 1, n), rng.uniform(-5, 5)


def legendre_range(C):
    """Independent oracle: one curve's extremes from numpy.polynomial's own roots."""
    curve = Legendre(C)
    roots = curve.deriv().roots()
    real = roots[np.abs(roots.imag) <= 1e-9].real
    s = np.concatenate([[-1.0, 1.0], real[np.abs(real) <= 1.0]])
    values = curve(s)
    return values.min(), values.max()


@pytest.mark.parametrize("shape, centre, expected", [(0.8, 0.0, 3.0), (-0.1, 2.0, -3.0)])
def test_degree_one_is_a_straight_line_over_the_whole_span(shape, centre, expected):
    """A line peaks at the travel's ends: amplitude 3 gives +-3 about the centre."""
    C = scaled_legendre(np.array([[shape]]), np.array([3.0]), centre)
    np.testing.assert_allclose(C[:, 0], [centre, expected], rtol=1e-15, atol=1e-15)


def test_concave_curve_peaking_at_an_end_spans_what_is_drawn():
    """s - 0.3 s^2 = P1 - 0.2 P2 - 0.1 rises over all of [-1, 1]: ends -1.3 and 0.7."""
    C = scaled_legendre(np.array([[1.0], [-0.2]]), np.array([0.7]), 0.0)
    ends = legendre.legval(np.array([-1.0, 1.0]), C[:, 0])
    np.testing.assert_allclose(ends, [-0.7, 0.7], rtol=1e-15)
    # the same curve rescaled: gain 0.7 / 1.0 on the shape, centred
    np.testing.assert_allclose(C[:, 0], [0.7 * 0.2, 0.7, -0.14], rtol=1e-15)


def test_flat_shape_is_the_centre():
    C = scaled_legendre(np.zeros((3, 2)), np.array([1.0, 2.0]), 4.0)
    np.testing.assert_array_equal(C, [[4.0, 4.0], [0, 0], [0, 0], [0, 0]])


@pytest.mark.parametrize("degree", range(1, 13))
def test_every_curve_spans_its_amplitude_against_numpy_roots(degree):
    for seed in range(3):
        shape, amplitude, centre = random_shapes(100 * degree + seed, degree, 150)
        C = scaled_legendre(shape, amplitude, centre)
        for i in range(len(amplitude)):
            low, high = legendre_range(C[:, i])
            tol = 1e-9 * amplitude[i]
            assert high == pytest.approx(centre + amplitude[i], abs=tol), (seed, i)
            assert low == pytest.approx(centre - amplitude[i], abs=tol), (seed, i)


@pytest.mark.parametrize("degree", range(1, 13))
def test_no_curve_leaves_its_band_on_a_dense_grid(degree):
    """20001 points: the curve stays within centre +- amplitude, and comes close to both."""
    s = np.linspace(-1.0, 1.0, 20001)
    for seed in range(2):
        shape, amplitude, centre = random_shapes(7 + 31 * degree + seed, degree, 200)
        values = legendre.legval(s, scaled_legendre(shape, amplitude, centre))  # (n, 20001)
        excess = np.maximum(values.max(axis=1) - centre, centre - values.min(axis=1))
        assert np.all(excess <= amplitude * (1 + 1e-12) + 1e-15), seed
        # grid spacing 1e-4 can miss a sharp peak by ~ f'' h^2 / 8, far below 1e-3 here
        np.testing.assert_allclose(values.max(axis=1) - centre, amplitude, rtol=1e-3)
        np.testing.assert_allclose(centre - values.min(axis=1), amplitude, rtol=1e-3)


def test_range_of_chebyshev_polynomials_with_interior_extremes():
    """T_n has n - 1 interior extremes of exactly +-1, between a coarse grid's points."""
    for n in range(1, 13):
        c = chebyshev.cheb2poly(np.eye(n + 1)[n])[:, None] * np.array([1.0, -2.5])
        low, high = power_series_range(c)
        # power-series coefficients up to 2^(n-1): rounding in evaluating them
        np.testing.assert_allclose(low, [-1.0, -2.5], rtol=1e-12 * 2**n)
        np.testing.assert_allclose(high, [1.0, 2.5], rtol=1e-12 * 2**n)


@pytest.mark.parametrize(
    "coefficients, low, high",
    [
        ([0.25, -1.0, 1.0], 0.0, 2.25),  # (s - 1/2)^2: vertex inside
        ([0.0, 0.0, 0.0, 1.0], -1.0, 1.0),  # s^3: double root of the derivative, no extreme
        ([1.0, 3.0, 0.0, 0.0], -2.0, 4.0),  # vanishing leading terms: a line
        ([2.0, 0.0, 0.0, 0.0, 0.0, 0.0], 2.0, 2.0),  # constant, companion path
        ([0.0, -0.75, 0.0, 1.0, 0.0, 0.0], -0.25, 0.25),  # s^3 - 3/4 s, zero leading coefficient
        ([0.0, 0.0, -2.0, 0.0, 1.0], -1.0, 0.0),  # s^4 - 2 s^2, minima at +-1
        ([0.0, 1.0], -1.0, 1.0),
        ([5.0], 5.0, 5.0),
    ],
)
def test_range_of_known_polynomials(coefficients, low, high):
    got_low, got_high = power_series_range(np.array(coefficients, float)[:, None])
    assert got_low[0] == pytest.approx(low, abs=1e-14)
    assert got_high[0] == pytest.approx(high, abs=1e-14)


def test_range_batch_against_per_polynomial_roots():
    """Mixed degrees in one batch (zero leading coefficients), against numpy.polynomial."""
    rng = np.random.default_rng(3)
    c = rng.normal(size=(9, 400))
    c[-1, ::3] = 0.0
    c[-2:, ::5] = 0.0
    low, high = power_series_range(c)
    for i in range(c.shape[1]):
        p = Polynomial(c[:, i])
        roots = p.deriv().roots()
        real = roots[np.abs(roots.imag) < 1e-9].real
        values = p(np.concatenate([[-1.0, 1.0], real[np.abs(real) <= 1.0]]))
        assert low[i] == pytest.approx(values.min(), abs=1e-12)
        assert high[i] == pytest.approx(values.max(), abs=1e-12)


# --- Periodic profiles against the field's sampling (defect: the paper field aliased) ---


def test_phase_gap_of_simple_samplings():
    assert phase_gap(np.arange(0.0, 200.0, 20.0), 10.0) == (1, 1.0)  # two periods apart
    phases, gap = phase_gap(np.arange(0.0, 30.0, 2.5), 10.0)
    assert (phases, gap) == (4, pytest.approx(0.25))
    phases, gap = phase_gap(-np.linspace(-100, 100, 12), 10.0)
    assert (phases, gap) == (11, pytest.approx(1 / 11))
    assert phase_gap([3.0], 7.0) == (1, 1.0)
    # a wrap-around: phases 0.95 and 0.05 are 0.1 apart, the gap is the other side
    assert phase_gap([9.5, 10.5], 10.0) == (2, pytest.approx(0.9))


@pytest.mark.parametrize("seed", range(20))
def test_the_worst_over_the_field_is_at_least_cos_pi_gap(seed):
    """Brute force over the profile's phase: the bound the criterion rests on holds."""
    rng = np.random.default_rng(seed)
    period = rng.uniform(1.0, 20.0)
    q = rng.uniform(-150, 150, rng.integers(1, 12))
    _, gap = phase_gap(q, period)
    phi = np.linspace(0.0, 2.0 * np.pi, 4001)
    worst = np.abs(np.sin(2.0 * np.pi * q[:, None] / period + phi)).max(axis=0).min()
    assert worst >= np.cos(np.pi * min(gap, 0.5)) - 1e-6
    assert bool(periodic_resolution_warnings(q, period)) == (gap > 0.25 + 1e-9)


def test_commensurate_field_warns_and_names_the_source():
    q = -np.linspace(-100.0, 100.0, 11)
    (message,) = periodic_resolution_warnings(q, 10.0, name="delta23sx")
    assert message.startswith("delta23sx: ") and "commensurate" in message
    assert "fold onto 1 phase," in message and "0%" in message
    (message,) = periodic_resolution_warnings(-np.linspace(-100.0, 100.0, 13), 10.0)
    assert "fold onto 3 phases" in message and "50%" in message  # cos(pi / 3)
    (message,) = periodic_resolution_warnings([0.0, 1.0, 2.0, 3.0], 10.0)
    assert "gap of 70%" in message
    assert periodic_resolution_warnings(np.arange(0.0, 10.0, 2.5), 10.0) == []
    assert periodic_resolution_warnings([0.0, 2.5, 5.0, 7.5], 10.0, min_phases=8) != []


@pytest.mark.parametrize(
    "args, parameter",
    [(([], 10.0), "positions_mm"), (([np.nan], 10.0), "positions_mm"), (([0.0], 0.0), "period_mm")],
)
def test_bad_arguments_name_the_parameter(args, parameter):
    from tolalloc.errors import ParameterError

    with pytest.raises(ParameterError, match=parameter):
        periodic_resolution_warnings(*args)
    with pytest.raises(ParameterError, match="min_phases"):
        periodic_resolution_warnings([0.0], 1.0, min_phases=1)


def lead_error_only(study, phase):
    """x image error (mm) at every field point of machines with only the 10 mm lead error."""
    from tolalloc.model.profiles import RailProfiles

    n = len(phase)
    rail = RailProfiles(n, study.chain.rail_joint.travel_mm)
    rail.add_periodic(0, np.full(n, 5e-3), phase, 10.0)
    ex, _ = study.model.image_error(np.zeros((n, len(study.sources))), study.field_mm, rail)
    return ex


def test_bundled_paper_field_resolves_its_lead_error(paper, write_study, paper_text):
    """The paper's own 11 x 11 grid sees one phase; the bundled field sees the peak."""
    phase = np.linspace(0.0, 2.0 * np.pi, 13)
    old = load_study(write_study(paper_text.replace("nx = 12", "nx = 11")))
    ex = lead_error_only(old, phase)
    assert ex.shape[1] == 121
    assert np.abs(ex - ex[:, :1]).max() < 1e-12  # the same error at every point
    # A sin(phi), up to the error's own shift of the crossing: k A^2 = 1.6e-5 mm
    np.testing.assert_allclose(ex[:, 0], 5e-3 * np.sin(phase), atol=2e-5)
    worst = np.abs(lead_error_only(paper, phase)).max(axis=1)
    assert np.all(worst >= 5e-3 * np.cos(np.pi / 11) - 2e-5)
    assert np.all(worst >= 5e-3 * np.cos(np.pi / 22) - 2e-5)  # |sin|: 22 phases a period
    q, _, _ = paper.model.camera_points(np.zeros((1, len(paper.sources))), paper.field_mm)
    tol = paper.tolerances["delta23sx"]
    assert periodic_resolution_warnings(q[0], tol.period_mm) == []
    assert periodic_resolution_warnings(-old.field_mm[:, 0], tol.period_mm) != []


def test_rail_profile_values_are_their_closed_forms():
    """Each part against its own formula: Legendre over the travel, sine, table, constants."""
    from tolalloc.model.profiles import RailProfiles

    rng = np.random.default_rng(4)
    n, lo, hi = 3, -40.0, 160.0
    rail = RailProfiles(n, (lo, hi))
    C = rng.normal(size=(4, n))
    amplitude, phase = rng.uniform(1, 2, n), rng.uniform(0, 6, n)
    rail.add_polynomial(1, C)
    rail.add_polynomial(1, C[:2])
    rail.add_periodic(0, amplitude, phase, 7.0)
    rail.add_table(5, [lo, 60.0, hi], [1.0, -3.0, 5.0])
    rail.add_constant(2, np.array([1.0, 2.0, 3.0]))
    rail.add_constant(2, np.array([0.5, 0.5, 0.5]))
    extra = rng.normal(size=(n, 6))
    q = rng.uniform(lo, hi, (n, 9))
    values = [np.broadcast_to(v, q.shape) for v in rail(q, extra)]
    s = (2.0 * q - lo - hi) / (hi - lo)
    poly = np.stack(
        [legendre.legval(s[i], C[:, i]) + legendre.legval(s[i], C[:2, i]) for i in range(n)]
    )
    np.testing.assert_allclose(values[1], extra[:, 1:2] + poly, rtol=1e-12)
    sine = amplitude[:, None] * np.sin(2.0 * np.pi * q / 7.0 + phase[:, None])
    np.testing.assert_allclose(values[0], extra[:, :1] + sine, rtol=1e-12)
    table = np.where(q < 60.0, 1.0 - 4.0 * (q - lo) / 100.0, -3.0 + 8.0 * (q - 60.0) / 100.0)
    np.testing.assert_allclose(values[5], extra[:, 5:] + table, rtol=1e-12)
    constant = np.broadcast_to(extra[:, 2:3] + [[1.5], [2.5], [3.5]], q.shape)
    np.testing.assert_allclose(values[2], constant, rtol=1e-15)
    for k in (3, 4):
        np.testing.assert_array_equal(values[k], np.broadcast_to(extra[:, k : k + 1], q.shape))
    assert rail.varies and not RailProfiles(n, (lo, hi)).varies
    packed = rail.packed(extra)
    np.testing.assert_array_equal(packed.constant, rail.constant + extra)
    np.testing.assert_array_equal(rail.packed().constant, rail.constant)
    assert list(packed.kinds) == [0, 0, 1, 2] and list(packed.components) == [1, 1, 0, 5]
    assert (packed.s_scale, packed.s_offset) == (2.0 / 200.0, -120.0 / 200.0)


def test_packed_series_are_the_sum_of_the_parts_and_constants():
    """The kernel's merged series per component against the rail's own values."""
    from tolalloc.model.profiles import RailProfiles

    rng = np.random.default_rng(9)
    n, lo, hi = 5, -40.0, 160.0
    rail = RailProfiles(n, (lo, hi))
    rail.add_polynomial(1, rng.normal(size=(4, n)))
    rail.add_polynomial(1, rng.normal(size=(2, n)))
    rail.add_polynomial(4, rng.normal(size=(7, n)))
    rail.add_periodic(0, np.ones(n), np.zeros(n), 7.0)
    rail.add_constant(1, rng.normal(size=n))
    extra = rng.normal(size=(n, 6))
    packed = rail.packed(extra)
    poly = series_and_curvature(packed)[0]
    assert list(packed.poly_degree) == [-1, 3, -1, -1, 6, -1]
    q = rng.uniform(lo, hi, (n, 9))
    s = packed.s_scale * q + packed.s_offset
    values = rail(q, extra)
    for k in (1, 4):
        merged = np.stack([np.polyval(poly[i, k, ::-1], s[i]) for i in range(n)])
        np.testing.assert_allclose(merged, values[k], rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(poly[:, [0, 2, 3, 5]], 0.0)
    assert np.all(rail.packed().poly_degree == packed.poly_degree)


def test_a_rail_of_constants_only_is_the_static_machine(paper):
    """No varying part: the profile kernel's Newton crossing gives the closed form's numbers."""
    from tolalloc.model.profiles import RailProfiles

    rng = np.random.default_rng(6)
    n, cols = 4, paper.model._rail_columns
    static = rng.normal(size=(n, len(paper.sources))) * 1e-4
    rail = RailProfiles(n, paper.chain.rail_joint.travel_mm)
    for k in range(6):
        rail.add_constant(k, rng.normal(size=n) * 1e-4)
    whole = static.copy()
    whole[:, cols] += rail.constant
    expected = paper.model.image_error(whole, paper.field_mm)
    for got, want in zip(
        paper.model.image_error(static, paper.field_mm, rail), expected, strict=True
    ):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)
