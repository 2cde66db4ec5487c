"""Monte Carlo oracles: closed-form quantiles, RSS of the Jacobian, rail profiles
against static sources and closed forms, and bit-identical reruns."""

from __future__ import annotations

import numpy as np
import pytest
import reference
from scipy import stats

import tolalloc
from tolalloc.analysis.backends import LocalBackend
from tolalloc.analysis.montecarlo import BLOCK_SIZE, run_blocks, simulate
from tolalloc.analysis.sampling import InputSpace

N = 64 * BLOCK_SIZE  # 131072


def quantile_tolerance(q, n):
    """4 standard errors of an empirical quantile of a uniform, plus histogram resolution."""
    return 4.0 * np.sqrt(q * (1 - q) / n) + 1e-3


@pytest.mark.parametrize(
    "source, band, direction",
    [("delta12x", 10.0, "x"), ("eps56x", 5.0, "y")],
    ids=["linear", "angular"],
)
def test_one_uniform_source_gives_uniform_worst_error(with_tolerances, source, band, direction):
    study = with_tolerances(f'{source} = {{ band = {band}, distribution = "uniform" }}\n')
    result = simulate(study, N, seed=11)
    d = "xy".index(direction)
    i = study.sources.index(source)
    top = np.abs(tolalloc.jacobian_px(study)[d, :, i]).max() * band  # max|S| t, px
    for key, q in (("p50", 0.5), ("p95", 0.95), ("p99", 0.99), ("p99_73", 0.9973)):
        got = result.quantiles[direction][key] / top
        assert got == pytest.approx(q, abs=quantile_tolerance(q, N)), key
    assert result.quantiles[direction]["max"] <= top * (1 + 1e-4)
    assert result.quantiles[direction]["max"] > top * (1 - 1e-3)


def test_per_point_spread_matches_rss_of_jacobian(with_tolerances, paper):
    """Chi-squared test of the sample variance at every point (Bonferroni over points)."""
    body = "".join(f"{s} = {{ band = {b} }}\n" for s, b in paper_bands(paper))
    study = with_tolerances(body)
    n = 16 * BLOCK_SIZE
    result = simulate(study, n, seed=5)
    J = tolalloc.jacobian_px(study)  # (2, m, S)
    sigma = np.array(
        [study.tolerances[s].half_width / 3 if s in study.tolerances else 0 for s in study.sources]
    )
    expected = np.sqrt((J * sigma) ** 2 @ np.ones(len(sigma)))  # (2, m)
    m = J.shape[1]
    alpha = 1e-4 / (2 * m)
    lo, hi = stats.chi2.ppf([alpha / 2, 1 - alpha / 2], n - 1) / (n - 1)
    ratio = (result.std_px.T / expected) ** 2
    assert np.all((ratio > lo) & (ratio < hi)), (ratio.min(), ratio.max(), lo, hi)
    # Means are zero within 5 standard errors.
    assert np.all(np.abs(result.mean_px.T) < 5 * expected / np.sqrt(n))


def paper_bands(paper):
    """Static normal bands for every non-rail source of the paper study."""
    rail = set(paper.chain.rail_joint.sources)
    return [(s, 10.0) for s in paper.sources if s not in rail]


def test_constant_rail_profile_equals_static_source(with_tolerances):
    """delta23sz (rail) and delta12z (base) have the same sensitivity everywhere."""
    rail = with_tolerances('delta23sz = { band = 3, profile = "constant" }\n', "a.toml")
    static = with_tolerances("delta12z = 3\n", "b.toml")
    a, b = simulate(rail, 4 * BLOCK_SIZE, seed=2), simulate(static, 4 * BLOCK_SIZE, seed=2)
    assert a.within == b.within
    np.testing.assert_array_equal(a.hist, b.hist)
    np.testing.assert_allclose(a.mean_px, b.mean_px, rtol=1e-9, atol=1e-12)


def test_varying_path_equals_static_source(with_tolerances, tmp_path):
    """A zero table plus a random constant goes through the Newton crossing."""
    (tmp_path / "zero.csv").write_text("position_mm,value\n-200,0\n200,0\n")
    rail = with_tolerances(
        'delta23sz = { profile = "table", table = "zero.csv", band = 3 }\n', "a.toml"
    )
    static = with_tolerances("delta12z = 3\n", "b.toml")
    assert InputSpace(rail).varies_along_rail
    a, b = simulate(rail, 2 * BLOCK_SIZE, seed=2), simulate(static, 2 * BLOCK_SIZE, seed=2)
    assert a.within == b.within
    np.testing.assert_allclose(a.mean_px, b.mean_px, rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(a.std_px, b.std_px, rtol=1e-9)


def test_linear_ramp_table_gives_closed_form_error(with_tolerances, tmp_path):
    """Positioning error e(q) = a + b q: the point at x crosses at q* = -(x + a)/(1 + b),
    so its x image error is (a - b x)/(1 + b)."""
    a_um, b_um_per_mm = 2.0, 0.05
    q = np.array([-150.0, 0.0, 150.0])
    rows = "".join(f"{p},{a_um + b_um_per_mm * p}\n" for p in q)
    (tmp_path / "ramp.csv").write_text("position_mm,value\n" + rows)
    study = with_tolerances('delta23sx = { profile = "table", table = "ramp.csv" }\n')
    machines = InputSpace(study).map(np.zeros((1, 0)))
    ex, ey = study.model.image_error(machines.errors, study.field_mm, machines.rail)
    a, b, x = a_um * 1e-3, b_um_per_mm * 1e-3, study.field_mm[:, 0]
    np.testing.assert_allclose(ex[0], (a - b * x) / (1 + b), rtol=0, atol=1e-13)
    np.testing.assert_allclose(ey[0], 0.0, atol=1e-15)


def paper_spec(study):
    def branch(joints):
        return [(j.name, j.offset_mm, j.prismatic) for j in joints]

    return {"object": branch(study.chain.object), "camera": branch(study.chain.camera)}


def test_newton_crossing_matches_reference_root_finder(paper):
    """Profiles on: the model against brentq on the vector-walk reference."""
    space = InputSpace(paper)
    machines = space.map(np.random.default_rng(0).random((3, space.dimension)))
    ex, ey = paper.model.image_error(machines.errors, paper.field_mm, machines.rail)
    cols = paper.model._rail_columns
    spec = paper_spec(paper)
    for i in range(3):

        def errors_at(q, i=i):
            e = machines.errors[i].copy()
            rail = machines.rail(np.full((3, 1), q))
            e[cols] += [np.broadcast_to(c, (3, 1))[i, 0] for c in rail]
            return e

        for j in (0, 17, 60, 120):
            p = paper.field_mm[j]
            rx, ry = reference.image_error(spec, (72.0, 8.64e-3), errors_at, p, len(paper.sources))
            assert ex[i, j] == pytest.approx(rx, abs=1e-11)
            assert ey[i, j] == pytest.approx(ry, abs=1e-11)


def test_polynomial_and_periodic_profiles_stay_in_band(paper):
    space = InputSpace(paper)
    machines = space.map(np.random.default_rng(1).random((500, space.dimension)))
    lo, hi = paper.chain.rail_joint.travel_mm
    qs = np.broadcast_to(np.linspace(lo, hi, 4001), (500, 4001))
    values = machines.rail(qs)
    for k, name in enumerate(paper.chain.rail_joint.sources):
        tol = paper.tolerances[name]
        if tol.profile == "constant":
            continue  # a normal value may leave its +-3 sigma band
        v = np.broadcast_to(values[k], qs.shape) / paper.scale[paper.sources.index(name)]
        assert v.max() <= tol.upper * (1 + 1e-6) and v.min() >= tol.lower * (1 + 1e-6), name
        # Profiles use their band: some machines come near its edge.
        assert np.abs(v).max() > 0.9 * tol.upper, name


def test_same_seed_same_bits_whatever_the_scheduling(paper):
    sizes = [BLOCK_SIZE] * 5 + [123]
    one = run_blocks(paper, 9, 0, sizes, backend=LocalBackend(1))
    two = run_blocks(paper, 9, 0, sizes, backend=LocalBackend(2))
    head = run_blocks(paper, 9, 0, sizes[:3], backend=LocalBackend(2))
    split = run_blocks(paper, 9, 3, sizes[3:], total=head)
    for other in (two, split):
        assert other.n == one.n and other.within == one.within
        np.testing.assert_array_equal(other.hist, one.hist)
        np.testing.assert_array_equal(other.max, one.max)
        np.testing.assert_array_equal(other.moments.mean, one.moments.mean)
        np.testing.assert_array_equal(other.moments.m2, one.moments.m2)


def test_different_seed_different_numbers(paper):
    a, b = simulate(paper, 2048, seed=1), simulate(paper, 2048, seed=2)
    assert not np.array_equal(a.mean_px, b.mean_px)


def test_auto_samples_converges_and_reports(paper, monkeypatch):
    from tolalloc.analysis import montecarlo

    monkeypatch.setitem(montecarlo.AUTO, "start", 4 * BLOCK_SIZE)
    monkeypatch.setitem(montecarlo.AUTO, "yield_halfwidth", 0.01)
    monkeypatch.setitem(montecarlo.AUTO, "quantile_rtol", 0.02)
    result = simulate(paper, "auto", seed=3)
    assert result.auto and result.samples >= 8 * BLOCK_SIZE
    lo, hi = result.yield_ci
    assert (hi - lo) / 2 <= 0.01
    # The auto run's numbers are those of a fixed run of the same length.
    fixed = simulate(paper, result.samples, seed=3)
    assert fixed.within == result.within
    np.testing.assert_array_equal(fixed.mean_px, result.mean_px)


def test_yield_interval_is_wilson(paper):
    result = simulate(paper, 4096, seed=0)
    k, n = result.within, result.samples
    z = stats.norm.ppf(0.975)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert result.yield_ci == pytest.approx((centre - half, centre + half), rel=1e-9)
    assert result.ppm_out == pytest.approx(1e6 * (1 - p))


def test_stacks_are_the_closed_forms(at_points):
    """Two sources at one point: WC = sum |a| t, RSS = sqrt(sum a^2 t^2)."""
    study = at_points("delta12x = 10\neps56y = 20\n")
    r = simulate(study, 2048, seed=0)
    a1 = 1e-3 * 10 / 0.0304
    a2 = 385 * 20 * np.pi / 648000 / 0.0304
    assert r.direction("x")["wc_px"] == pytest.approx(a1 + a2, rel=1e-9)
    assert r.direction("x")["rss_px"] == pytest.approx(np.hypot(a1, a2), rel=1e-9)
    assert r.direction("x")["bender_px"] == pytest.approx(1.5 * np.hypot(a1, a2), rel=1e-9)


def test_distributions_have_their_spread(with_tolerances):
    """One source per distribution at a single point: sample std against scipy's."""
    body = 'delta12x = { band = 10, distribution = "uniform" }\n'
    for dist, sd in (
        ("uniform", 10 / np.sqrt(3)),
        ("triangular", 10 / np.sqrt(6)),
        ("normal", 10 / 3),
        ("truncnormal", stats.truncnorm(-3, 3, scale=10 / 3).std()),
    ):
        study = with_tolerances(body.replace("uniform", dist), name=f"{dist}.toml")
        r = simulate(study, 16 * BLOCK_SIZE, seed=4)
        got = r.std_px[0, 0] * 0.0304 * 1e3  # back to um
        assert got == pytest.approx(sd, rel=0.02), dist


def test_mean_shift_moves_the_mean(with_tolerances):
    study = with_tolerances("delta12x = { band = 10, shift_fraction = 0.3 }\n")
    r = simulate(study, 8 * BLOCK_SIZE, seed=4)
    assert r.mean_px[:, 0] * 0.0304 * 1e3 == pytest.approx(
        np.full(len(study.field_mm), 3.0), abs=0.05
    )


def test_fixed_value_is_exact(with_tolerances):
    study = with_tolerances("delta12x = { value = 7.0 }\ndelta12y = 1\n")
    r = simulate(study, 2048, seed=4)
    np.testing.assert_allclose(r.mean_px[:, 0], 7e-3 / 0.0304, rtol=1e-12)
    np.testing.assert_allclose(r.std_px[:, 0], 0.0, atol=1e-12)
