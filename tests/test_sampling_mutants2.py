"""The sampler's grouped paths (sources sharing one inverse CDF, polynomial profiles of
one degree scaled together) checked source by source against expectations built
here: scipy's own ppf for each source, and each curve rebuilt from its Legendre
shape with its extrema found from the roots of its derivative. Written to kill the
mutants of analysis/sampling.py's ``_shared``/``_curves`` grouping and
``_scaled_curves`` that a single source per group lets live."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.polynomial import legendre as L
from scipy import stats

from tolalloc.analysis.sampling import InputSpace
from tolalloc.model.profiles import scaled_legendre

ARCSEC = np.pi / 648000
TINY = 2.0**-53

# Three cubics (two linear, one angular) and one quadratic, each with its own band.
CURVES = (
    'delta23sy = { band = [-1, 5], profile = "polynomial", degree = 3 }\n'
    'delta23sz = { band = [0, 4], profile = "polynomial", degree = 2 }\n'
    'eps23sy = { band = 8, profile = "polynomial", degree = 3 }\n'
    'eps23sz = { band = [-6, 2], profile = "polynomial", degree = 3 }\n'
    "delta12x = 10\n"
)
# name: (rail component, centre, half-width, drawing unit in mm or rad)
CURVE_SOURCES = {
    "delta23sy": (1, 2.0, 3.0, 1e-3),
    "delta23sz": (2, 2.0, 2.0, 1e-3),
    "eps23sy": (4, 0.0, 8.0, ARCSEC),
    "eps23sz": (5, -2.0, 4.0, ARCSEC),
}


def _expected_curve(shape, amplitude, centre, s):
    """centre + amplitude * f(s) rescaled so that it spans exactly [-1, 1], f being the
    Legendre series with coefficients ``shape`` (constant term 0); its extrema are at
    the real roots of f' inside [-1, 1] or at the ends."""
    f = np.concatenate([[0.0], shape])
    roots = L.legroots(L.legder(f)) if len(shape) > 1 else np.array([])
    roots = roots[np.isreal(roots)].real
    cand = np.concatenate([[-1.0, 1.0], roots[np.abs(roots) <= 1]])
    vals = L.legval(cand, f)
    top, bottom = vals.max(), vals.min()
    return centre + amplitude * (2 * L.legval(s, f) - top - bottom) / (top - bottom)


def test_polynomials_grouped_by_degree_are_each_their_own_curve(with_tolerances):
    study = with_tolerances(CURVES)
    space = InputSpace(study)
    u = np.random.default_rng(11).random((5, space.dimension))
    m = space.map(u)
    s = np.linspace(-1.0, 1.0, 41)
    rail = m.rail(np.broadcast_to(150.0 * s, (5, len(s))))
    for name, (component, centre, half, unit) in CURVE_SOURCES.items():
        col = space.names.index(f"{name}.amplitude")
        deg = 2 if name == "delta23sz" else 3
        for row in range(5):
            shape = 2 * u[row, col + 1 : col + 1 + deg] - 1
            want = _expected_curve(shape, half * u[row, col], centre, s)
            np.testing.assert_allclose(
                rail[component][row] / unit, want, rtol=1e-9, atol=1e-9, err_msg=name
            )


def test_a_shared_inverse_cdf_gives_each_source_scipys_bits(with_tolerances, tmp_path):
    """Sources of one distribution (delta12x, delta12y and a rail table in arcsec) and
    others of their own, normal and not: each column is scipy's ppf of its own u."""
    (tmp_path / "flat.csv").write_text("position_mm,value\n-150,1\n150,1\n")
    study = with_tolerances(
        "delta12x = 10\n"
        "delta12y = 10\n"
        "delta12z = { band = [-2, 6] }\n"
        'eps12x = { band = [-10, 25], shift = 2, distribution = "truncnormal" }\n'
        'eps12y = { band = 10, distribution = "uniform" }\n'
        "eps12z = { band = [-2, 6] }\n"
        'eps23sx = { profile = "table", table = "flat.csv", band = 10 }\n',
    )
    space = InputSpace(study)
    u = np.random.default_rng(3).random((64, space.dimension))
    u[0] = 0.0  # clipped to numpy's smallest step
    m = space.map(u)
    refs = {
        "delta12x": (stats.norm(0, 10 / 3), 1e-3),
        "delta12y": (stats.norm(0, 10 / 3), 1e-3),
        "delta12z": (stats.norm(2, 4 / 3), 1e-3),
        "eps12x": (stats.truncnorm(-19.5 / 17.5 * 3, 15.5 / 17.5 * 3, 9.5, 17.5 / 3), ARCSEC),
        "eps12y": (stats.uniform(-10, 20), ARCSEC),
        "eps12z": (stats.norm(2, 4 / 3), ARCSEC),
    }
    for name, (ref, unit) in refs.items():
        want = ref.ppf(np.clip(u[:, space.names.index(name)], TINY, 1 - TINY)) * unit
        got = m.errors[:, study.sources.index(name)]
        if ref.dist is stats.norm:
            np.testing.assert_array_equal(got, want, err_msg=name)
        else:
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-18, err_msg=name)
    # The table source rides on the rail: its constant is the shared normal's draw.
    col = space.names.index("eps23sx")
    want = stats.norm(0, 10 / 3).ppf(np.clip(u[:, col], TINY, 1)) + 1.0  # flat table of 1 arcsec
    got = m.rail(np.zeros((64, 1)))[3][:, 0] / ARCSEC
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_normal_sources_take_ndtri_without_scipys_ppf(with_tolerances, monkeypatch):
    """The shortcut exists for speed only (same bits as ppf): check that it is taken, by
    making the shared frozen normals' own ppf unusable, and that it is the closed form
    loc + scale * Phi^-1(u); a non-normal source still goes through its ppf."""
    from scipy import special

    from tolalloc.analysis.moments import frozen_distribution

    study = with_tolerances(
        "delta12x = 10\n"
        "delta12z = { band = [-2, 6] }\n"
        'eps12y = { band = 10, distribution = "uniform" }\n'
    )
    for name in ("delta12x", "delta12z"):
        dist = frozen_distribution(study.tolerances[name])
        monkeypatch.setattr(dist, "ppf", lambda *a, **k: pytest.fail("ppf of a normal"))
    space = InputSpace(study)
    u = np.random.default_rng(8).random((50, space.dimension))
    m = space.map(u)
    for name, loc, scale in (("delta12x", 0.0, 10 / 3), ("delta12z", 2.0, 4 / 3)):
        want = special.ndtri(u[:, space.names.index(name)]) * scale + loc
        got = m.errors[:, study.sources.index(name)] / 1e-3
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)
    got = m.errors[:, study.sources.index("eps12y")] / ARCSEC
    np.testing.assert_allclose(got, -10 + 20 * u[:, space.names.index("eps12y")], rtol=1e-12)


def test_polynomials_of_one_degree_are_scaled_in_one_call(with_tolerances, monkeypatch):
    """The grouping exists for speed (the per-source path gives the same bits): three
    cubics and a quadratic take two calls of the exact-extrema scaling, one a degree,
    each over all the curves of its degree."""
    from tolalloc.analysis import sampling

    calls = []

    def counted(shape, amplitude, centre):
        calls.append(shape.shape)
        return scaled_legendre(shape, amplitude, centre)

    monkeypatch.setattr(sampling, "scaled_legendre", counted)
    space = InputSpace(with_tolerances(CURVES))
    space.map(np.random.default_rng(2).random((7, space.dimension)))
    assert sorted(calls) == [(2, 7), (3, 21)]
