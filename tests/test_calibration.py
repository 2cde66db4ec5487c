"""Calibration oracles (issue 12): representable errors vanish, interpolating fits
leave nothing at the target, the residual operator is the hat-matrix formula,
target noise has covariance sigma^2 B (A^T A)^-1 B^T, rail profiles survive a
calibration that cannot represent them, lengths obey translation and scale,
and the Monte Carlo residual spread matches the projected first order.

Every expected value is built here from scratch (own design matrices, scipy
least squares, finite differences, root finding), never from the module under test.
"""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
import scipy.linalg
from scipy import optimize, stats

import tolalloc
from tolalloc.analysis import calibration as C
from tolalloc.analysis.sampling import InputSpace
from tolalloc.errors import StudyError
from tolalloc.study.calibration import (
    MAX_ALL_POINTS,
    Calibration,
    default_target,
    parse_calibration,
)

GRID = np.column_stack(
    [g.ravel() for g in np.meshgrid(np.linspace(-90, 90, 7), np.linspace(-80, 80, 5))]
)
#: 2.5 mm along the scan (four points per 10 mm lead period), 45 mm across.
DENSE = np.column_stack(
    [
        g.ravel()
        for g in np.meshgrid(np.linspace(-98.75, 98.75, 80), np.linspace(-90, 90, 5), indexing="ij")
    ]
)


def ideal_image(study, points):
    """Ideal image (x object mm, y image mm) of object points, (m, 2), straight from the model."""
    x, y = study.model.image(np.zeros((1, len(study.sources))), np.asarray(points, float))
    return np.column_stack([x[0], y[0]])


def fd_slope(study, points, h=1e-3):
    """dy_image / dy_object by central differences of the ideal image."""
    P = np.asarray(points, float)
    up, down = P + [0, h], P - [0, h]
    return (ideal_image(study, up)[:, 1] - ideal_image(study, down)[:, 1]) / (2 * h)


def monomials(coords, degree):
    """Total-degree monomials in raw (unnormalised) coordinates, built independently."""
    x, y = coords.T
    cols = [x**i * y**j for i in range(degree + 1) for j in range(degree + 1 - i)]
    return np.column_stack(cols)


def hat_residual(A, B, J_T, J_F):
    """J_F - B (A^T A)^-1 A^T J_T via scipy's least squares."""
    return J_F - B @ scipy.linalg.lstsq(A, J_T)[0]


# ----------------------------------------------------------------- parsing and bad input


def parse(paper, table=None, measurands=None, tolerances=None):
    doc = {"calibration": table} if table is not None else {}
    if measurands is not None:
        doc["measurand"] = measurands
    tols = paper.tolerances if tolerances is None else tolerances
    return parse_calibration("s.toml", doc, paper.field_mm, tols, paper.sources)


def test_absent_table_is_none_with_a_target_distinct_from_the_field(paper):
    cal = parse(paper)
    assert cal.model == "none" and cal.n_parameters == 0 and not cal.target_given
    nx, ny = (len(np.unique(paper.field_mm[:, k])) for k in range(2))
    assert len(cal.target_mm) == (nx - 1) * (ny - 1)  # the field grid's cell centres
    d = np.abs(cal.target_mm[:, None, :] - paper.field_mm[None, :, :]).sum(-1)
    assert d.min() > 1.0  # never on a field point
    assert np.all(np.abs(cal.target_mm) < 100)  # inside the field


def test_points_field_gets_a_shifted_target():
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 20.0]])
    np.testing.assert_allclose(default_target(pts), pts + [5.0, 10.0])
    row = np.array([[0.0, 3.0], [10.0, 3.0], [20.0, 3.0]])  # one row: not a 2-D grid
    np.testing.assert_allclose(default_target(row), row + [5.0, 1.0])


def test_measurands_are_named_by_position_by_default(paper):
    cal = parse(paper, measurands=[{"points": [[0, 0], [1, 0]]}, {"points": [[0, 0], [0, 1]]}])
    assert [m.name for m in cal.measurands] == ["m1", "m2"]


def test_bundled_calibrated_study_parses(paper):
    path = paper.path.parent / "line_scan_paper_calibrated.toml"
    doc = tomllib.loads(path.read_text())
    cal = parse_calibration(path, doc, paper.field_mm, paper.tolerances, paper.sources)
    assert cal.model == "affine" and cal.target_given
    np.testing.assert_allclose(cal.target_noise_px, [0.05, 0.05])
    assert [m.name for m in cal.measurands] == ["span_x", "span_y", "diagonal"]
    x = np.unique(cal.target_mm[:, 0])
    assert np.diff(x).max() <= 10.0 / 4 + 1e-9  # resolves the 10 mm lead period
    assert not np.isin(x, paper.field_mm[:, 0]).any()


@pytest.mark.parametrize(
    "table, key, words",
    [
        ({"model": "spline"}, "[calibration] model", "expected one of"),
        ({"model": "polynomial", "degree": 1}, "[calibration] degree", "2 or more"),
        ({"model": "polynomial"}, "[calibration] degree", "missing"),
        ({"model": "affine", "degree": 2}, "[calibration] degree", "only model"),
        ({"target_noise_px": -0.1}, "[calibration] target_noise_px", ">= 0"),
        ({"target_noise_px": [0.1, -1]}, "[calibration] target_noise_px[1]", ">= 0"),
        ({"colour": 1}, "[calibration]", "unknown key"),
        (
            {"model": "affine", "target": {"points": [[0, 0], [1, 1]]}},
            "[calibration] target",
            "too few points",
        ),
        (
            {"model": "affine", "target": {"points": [[0, 0], [1, 1], [2, 2], [5, 5]]}},
            "[calibration] target",
            "collinear",
        ),
        (
            {"model": "similarity", "target": {"points": [[3, 3]]}},
            "[calibration] target",
            "too few points",
        ),
        (
            {
                "model": "polynomial",
                "degree": 2,
                "target": {
                    "points": [[50 * np.cos(a), 50 * np.sin(a)] for a in np.linspace(0, 6, 12)]
                },
            },
            "[calibration] target",
            "conic",
        ),
        (
            {"model": "offset", "target": {"x_mm": [1, 0], "nx": 2, "y_mm": [0, 1], "ny": 2}},
            "[calibration] target.x_mm",
            "low < high",
        ),
        ({"drift": {"eps99": 5}}, "[calibration] drift eps99", "unknown source"),
        ({"drift": {"eps65x": 5}}, "[calibration] drift eps65x", "did you mean 'eps56x'?"),
        ({"drift": {"delta23sx": 5}}, "[calibration] drift delta23sx", "constant along"),
        ({"drift": {"delta12x": -5}}, "[calibration] drift delta12x", "greater than zero"),
        ({"drift": {"delta12x": {"band": 5, "lock": True}}}, "[calibration] drift delta12x", ""),
    ],
)
def test_bad_calibration_names_file_and_key(paper, table, key, words):
    with pytest.raises(StudyError) as info:
        parse(paper, table)
    assert info.value.path == "s.toml"
    assert info.value.key == key
    assert words in info.value.detail


def test_conic_target_is_fine_for_affine(paper):
    pts = [[50 * np.cos(a), 50 * np.sin(a)] for a in np.linspace(0, 6, 12)]
    cal = parse(paper, {"model": "affine", "target": {"points": pts}})
    assert cal.n_parameters == 6


@pytest.mark.parametrize(
    "entries, key, words",
    [
        ([{"name": "a", "points": [[0, 0]]}], "[[measurand]] #1 points", "at least 2"),
        ([{"name": "a", "points": [[0, 0], [1, 0], [2, 0]]}], "[[measurand]] #1 points", "two"),
        ([{"name": "a", "points": [[0, 0], [0, 0]]}], "[[measurand]] #1 points", "coincide"),
        (
            [{"name": "a", "points": [[0, 0], [1, 0]]}, {"name": "a", "points": [[0, 0], [0, 1]]}],
            "[[measurand]] #2 name",
            "duplicate",
        ),
        (
            [{"points": [[k, 0] for k in range(MAX_ALL_POINTS + 1)], "pairs": "all"}],
            "[[measurand]] #1 pairs",
            f"at most {MAX_ALL_POINTS}",
        ),
        ([{"points": [[0, 0], [1, 0]], "pairs": "some"}], "[[measurand]] #1 pairs", "one of"),
        ([{"points": [[0, 0], [1, 0]], "unit": "um"}], "[[measurand]] #1", "unknown key"),
    ],
)
def test_bad_measurand_names_file_and_key(paper, entries, key, words):
    with pytest.raises(StudyError) as info:
        parse(paper, measurands=entries)
    assert (info.value.path, info.value.key) == ("s.toml", key)
    assert words in info.value.detail


def test_all_pairs(paper):
    pts = [[0, 0], [30, 0], [0, 40], [30, 40]]
    cal = parse(paper, measurands=[{"name": "p", "points": pts, "pairs": "all"}])
    assert len(cal.measurands) == 6
    assert sorted(round(m.length_mm, 9) for m in cal.measurands) == [30, 30, 40, 40, 50, 50]


def test_with_model_checks_rank(paper):
    cal = parse(paper, {"target": {"points": [[0, 0], [1, 0], [0, 1]]}})
    assert cal.with_model("affine").n_parameters == 6
    with pytest.raises(StudyError, match="12 parameters"):
        cal.with_model("polynomial", 2)


def test_a_target_on_a_line_of_the_image_only_is_refused(paper, paper_text, write_study):
    """Collinear on the image, where the affine fit is made, but not on the object."""
    X = np.array([-60.0, -20.0, 20.0, 60.0])
    Y = [optimize.brentq(lambda y, x=x: ideal_image(paper, [[x, y]])[0, 1] - 0.2 * x, -99, 99)
         for x in X]  # fmt: skip
    pts = np.column_stack([X, Y])
    image = ideal_image(paper, pts)
    np.testing.assert_allclose(image[:, 1], 0.2 * image[:, 0], atol=1e-12)
    s = np.linalg.svd(np.column_stack([np.ones(4), X, Y]), compute_uv=False)
    assert s[-1] / s[0] > 1e-6  # a clear triangle on the object: its own check passes
    assert parse(paper, {"model": "affine", "target": {"points": pts.tolist()}})
    table = f"\n[calibration]\ntarget = {{ points = {pts.tolist()} }}\n"
    with pytest.raises(StudyError) as info:
        tolalloc.load_study(write_study(paper_text + table + 'model = "affine"\n'))
    assert info.value.key == "[calibration] target"
    assert "on the image" in info.value.detail and "2 of the 3" not in info.value.detail
    assert "determine only 4 of the 6" in info.value.detail
    raw = tolalloc.load_study(write_study(paper_text + table, "raw.toml"))
    with pytest.raises(StudyError, match="on the image"):
        raw.with_calibration("affine")
    assert raw.with_calibration("rigid").calibration.n_parameters == 3  # fitted on the object


# ----------------------------------------------------------------- geometry


def test_local_slope_is_the_derivative_of_the_ideal_image(paper):
    g = C.ideal_geometry(paper.model, GRID)
    np.testing.assert_allclose(g.slope, fd_slope(paper, GRID), rtol=1e-8)
    np.testing.assert_allclose(g.image, ideal_image(paper, GRID))
    np.testing.assert_allclose(g.q, -GRID[:, 0], atol=1e-9)  # the paper machine scans x at -x


# ----------------------------------------------------------------- representable errors


@pytest.mark.parametrize(
    "model, degree", [("offset", 0), ("affine", 1), ("polynomial", 2), ("polynomial", 3)]
)
def test_representable_error_leaves_zero_residual(paper, model, degree):
    rng = np.random.default_rng(1)
    cal = Calibration(model, degree if model == "polynomial" else 0, GRID)
    fit = C.Correction(cal, paper.model, paper.field_mm)
    T, F = ideal_image(paper, GRID), ideal_image(paper, paper.field_mm)
    n_mono = (degree + 1) * (degree + 2) // 2
    coeffs = rng.normal(size=(2, 5, n_mono)) * 10.0 ** -(2 + np.arange(n_mono) % 3)
    e_T = np.stack([coeffs[d] @ monomials(T, degree).T for d in range(2)])
    e_F = np.stack([coeffs[d] @ monomials(F, degree).T for d in range(2)])
    r = fit.residual(e_T, e_F)
    assert np.abs(r).max() < 1e-9 * np.abs(e_F).max()
    # One degree more is not absorbed: the test can fail.
    up = np.stack([(T[:, 0] / 100) ** (degree + 1)] * 2)[:, None]
    upF = np.stack([(F[:, 0] / 100) ** (degree + 1)] * 2)[:, None]
    assert np.abs(fit.residual(up, upF)).max() > 1e-3


@pytest.mark.parametrize("model", ["rigid", "similarity"])
def test_rigid_motion_in_object_coordinates_leaves_zero_residual(paper, model):
    """A translation, rotation (and scale) of the object, mapped to model units by the slope."""
    cal = Calibration(model, 0, GRID)
    fit = C.Correction(cal, paper.model, paper.field_mm)
    t, theta, s = np.array([0.01, -0.02]), 2e-4, 3e-4 if model == "similarity" else 0.0

    def errors(P):
        e_obj = t + theta * np.column_stack([-P[:, 1], P[:, 0]]) + s * P
        return np.stack([e_obj[:, 0], e_obj[:, 1] * fd_slope(paper, P)])[:, None]

    r = fit.residual(errors(GRID), errors(paper.field_mm))
    assert np.abs(r).max() < 1e-8 * 0.02
    if model == "rigid":  # a scale is not a rigid motion
        P = paper.field_mm
        e = np.stack([1e-4 * GRID[:, 0], 1e-4 * GRID[:, 1] * fd_slope(paper, GRID)])[:, None]
        eF = np.stack([1e-4 * P[:, 0], 1e-4 * P[:, 1] * fd_slope(paper, P)])[:, None]
        assert np.abs(fit.residual(e, eF)).max() > 1e-3


@pytest.mark.parametrize(
    "model, degree, n_points", [("offset", 0, 1), ("affine", 0, 3), ("polynomial", 2, 6)]
)
def test_interpolating_fit_leaves_zero_residual_at_the_target(paper, model, degree, n_points):
    rng = np.random.default_rng(2)
    pts = rng.uniform(-90, 90, size=(n_points, 2))
    cal = Calibration(model, degree, pts)
    fit = C.Correction(cal, paper.model, pts)
    e = rng.normal(size=(2, 4, n_points))
    assert np.abs(fit.residual(e, e)).max() < 1e-10
    # Judged elsewhere, it does leave something.
    far = C.Correction(cal, paper.model, paper.field_mm)
    if model != "offset":
        e_far = rng.normal(size=(2, 4, len(paper.field_mm)))
        assert np.abs(far.residual(e, e_far)).max() > 0.1


# ----------------------------------------------------------------- residual operator


@pytest.mark.parametrize("degree", [1, 2])
def test_residual_operator_is_the_hat_matrix_formula(paper, degree):
    model = "affine" if degree == 1 else "polynomial"
    cal = Calibration(model, 0 if degree == 1 else degree, DENSE)
    fit = C.Correction(cal, paper.model, paper.field_mm)
    J_T, J_F = paper.model.jacobian(DENSE), paper.model.jacobian(paper.field_mm)
    A = monomials(ideal_image(paper, DENSE), degree)
    B = monomials(ideal_image(paper, paper.field_mm), degree)
    expected = np.stack([hat_residual(A, B, J_T[d], J_F[d]) for d in range(2)])
    got = fit.project(J_T, J_F)
    np.testing.assert_allclose(got, expected, atol=1e-9 * np.abs(J_F).max())
    assert np.abs(got).max() < 0.5 * np.abs(J_F).max()  # it did remove something


def test_similarity_operator_is_the_hat_matrix_in_object_coordinates(paper):
    fit = C.Correction(Calibration("similarity", 0, GRID), paper.model, paper.field_mm)
    J_T, J_F = paper.model.jacobian(GRID), paper.model.jacobian(paper.field_mm)
    sT, sF = fd_slope(paper, GRID), fd_slope(paper, paper.field_mm)

    def design(P):
        X, Y = P.T
        one, zero = np.ones_like(X), np.zeros_like(X)
        return np.vstack([np.column_stack([one, zero, -Y, X]), np.column_stack([zero, one, X, Y])])

    stack_T = np.vstack([J_T[0], J_T[1] / sT[:, None]])
    stack_F = np.vstack([J_F[0], J_F[1] / sF[:, None]])
    R = hat_residual(design(GRID), design(paper.field_mm), stack_T, stack_F)
    m = len(paper.field_mm)
    expected = np.stack([R[:m], R[m:] * sF[:, None]])
    np.testing.assert_allclose(fit.project(J_T, J_F), expected, atol=1e-7 * np.abs(J_F).max())


def test_exact_path_matches_the_first_order_for_small_errors(with_tolerances):
    study = with_tolerances("delta12x = 1\neps15x = 1\neps56x = 1\ndelta34y = 1\n")
    fit = C.Correction(Calibration("affine", 0, GRID), study.model, study.field_mm)
    errors = np.zeros((1, len(study.sources)))
    i = study.sources.index("eps56x")
    errors[0, i] = 1e-7
    from tolalloc.analysis.sampling import Machines

    r = C.calibrated_errors(study, fit, Machines(errors, None))[:, 0]
    lin = fit.project(study.model.jacobian(GRID), study.model.jacobian(study.field_mm))[:, :, i]
    np.testing.assert_allclose(r, lin * 1e-7, atol=1e-6 * np.abs(lin * 1e-7).max())


# ----------------------------------------------------------------- target noise


def test_target_noise_covariance_is_sigma2_B_AtA_inv_Bt(with_tolerances):
    """A perfect machine, 0.3 px feature noise: Monte Carlo against the closed form."""
    study = with_tolerances("delta12x = 1\n")
    cal = Calibration("affine", 0, GRID, True, np.array([0.3, 0.3]))
    fit = C.Correction(cal, study.model, study.field_mm)
    sigma = 0.3 * np.array([study.camera.scan_pitch_mm, study.camera.pixel_pitch_mm])
    A = monomials(ideal_image(study, GRID), 1)
    B = monomials(ideal_image(study, study.field_mm), 1)
    closed = B @ np.linalg.solve(A.T @ A, B.T)  # (A^T A)^-1 via a solve, then sigma^2
    got = fit.noise_covariance(sigma)
    for d in range(2):
        expected = sigma[d] ** 2 * closed
        np.testing.assert_allclose(got[d, :, d, :], expected, atol=1e-9 * expected.max())
    assert np.abs(got[0, :, 1, :]).max() < 1e-12 * np.abs(got).max()  # directions apart
    diagonal = fit.noise_variance(sigma)  # the stacks' share, without the (2 m)^2 matrix
    for d in range(2):
        expected = sigma[d] ** 2 * np.diag(closed)
        np.testing.assert_allclose(diagonal[d], expected, rtol=1e-10)

    n = 20000
    rng = np.random.default_rng(3)
    noise = rng.normal(size=(2, n, len(GRID))) * sigma[:, None, None]
    from tolalloc.analysis.sampling import Machines

    machines = Machines(np.zeros((n, len(study.sources))), None)
    r = C.calibrated_errors(study, fit, machines, noise=noise)
    var = r.var(axis=1, ddof=1)
    expected = sigma[:, None] ** 2 * np.diag(closed)[None]
    m = len(study.field_mm)
    alpha = 1e-4 / (2 * m)
    lo, hi = stats.chi2.ppf([alpha / 2, 1 - alpha / 2], n - 1) / (n - 1)
    ratio = var / expected
    assert np.all((ratio > lo) & (ratio < hi)), (ratio.min(), ratio.max())


def test_the_fits_noise_share_drawn_from_p_normals_has_the_closed_forms_covariance(
    with_tolerances,
):
    """A Monte Carlo block draws the target noise's share of each fit (p normals through
    ``noise_factor``), not 2 mt feature errors: its factor against ``solve diag(sigma^2)
    solve^T``, and the residual's variance and covariance on a perfect machine against
    ``sigma^2 B (A^T A)^-1 B^T`` (the same closed form as the feature noise above)."""
    study = with_tolerances("delta12x = 1\n")
    # Scattered, off-centre: the fit's parameters correlate (a symmetric grid would make
    # the factor diagonal, and a transposed factor would go unseen).
    target = np.random.default_rng(12).uniform([-60.0, -90.0], [95.0, 40.0], (30, 2))
    cal = Calibration("affine", 0, target, True, np.array([0.3, 0.2]))
    fit = C.Correction(cal, study.model, study.field_mm)
    sigma = np.array([0.3 * study.camera.scan_pitch_mm, 0.2 * study.camera.pixel_pitch_mm])
    r = fit.noise_factor(sigma)
    assert np.abs(np.triu(r, 1)).max() > 0.1 * np.abs(r).max()
    weights = np.repeat(sigma**2, len(target))
    cov = (fit.solve * weights) @ fit.solve.T
    np.testing.assert_allclose(r.T @ r, cov, atol=1e-12 * np.abs(cov).max())
    assert fit.noise_factor(sigma) is r  # kept: every block asks
    assert fit.draw_fit_noise(np.zeros(2), np.random.default_rng(0), 5) is None

    n = 40000
    draws = fit.draw_fit_noise(sigma, np.random.default_rng(4), n)
    assert draws.shape == (n, fit.solve.shape[0])
    from tolalloc.analysis.sampling import Machines

    machines = Machines(np.zeros((n, len(study.sources))), None)
    res = C.calibrated_errors(study, fit, machines, fit_noise=draws)
    A = monomials(ideal_image(study, target), 1)
    B = monomials(ideal_image(study, study.field_mm), 1)
    closed = B @ np.linalg.solve(A.T @ A, B.T)
    m = len(study.field_mm)
    alpha = 1e-4 / (2 * m)
    lo, hi = stats.chi2.ppf([alpha / 2, 1 - alpha / 2], n - 1) / (n - 1)
    ratio = res.var(axis=1, ddof=1) / (sigma[:, None] ** 2 * np.diag(closed)[None])
    assert np.all((ratio > lo) & (ratio < hi)), (ratio.min(), ratio.max())
    # Covariances between points too: the largest off-diagonal correlation, within 4.5 se.
    for d in range(2):
        got = np.corrcoef(res[d].T)
        want = closed / np.sqrt(np.outer(np.diag(closed), np.diag(closed)))
        assert np.abs(got - want).max() < 4.5 * (1 - want**2).max() / np.sqrt(n) + 1e-9
    assert np.abs(np.corrcoef(res[0, :, 0], res[1, :, 0])[0, 1]) < 4.5 / np.sqrt(n)


# ----------------------------------------------------------------- rail profiles


LEAD = 'delta23sx = { band = 5, profile = "periodic", period_mm = 10.0 }\n'


@pytest.mark.parametrize("model", ["offset", "affine"])
def test_calibration_keeps_a_lead_error_it_cannot_represent(with_tolerances, model):
    """A 10 mm lead error, target resolving the period: the residual keeps it.

    On the field grid (20 mm) the lead error is sampled at a single phase, so a
    first order with the profile taken as a constant would see an offset and
    claim the calibration removes it (residual zero).
    """
    study = with_tolerances(LEAD)
    fit = C.Correction(Calibration(model, 0, DENSE), study.model, study.field_mm)
    space = InputSpace(study)
    u = np.random.default_rng(4).random((2000, space.dimension))
    machines = space.map(u)
    raw = np.stack(study.model.image_error(machines.errors, study.field_mm, machines.rail))
    r = C.calibrated_errors(study, fit, machines)
    kept = np.sqrt((r**2).mean()) / np.sqrt((raw**2).mean())
    assert 0.9 < kept < 1.1, kept
    # First order with the profile expanded sees it too ...
    fo = C.first_order(study, Calibration(model, 0, DENSE))
    raw_var = (raw[0] ** 2).mean(axis=0)
    np.testing.assert_allclose(fo.variance()[0], raw_var, rtol=0.15)
    # ... where the constant-profile projection would claim it gone.
    i = study.sources.index("delta23sx")
    J_const = fit.project(study.model.jacobian(DENSE), study.model.jacobian(study.field_mm))
    assert np.abs(J_const[0, :, i]).max() < 1e-9


def test_table_profile_is_a_fixed_offset(with_tolerances, tmp_path):
    """A known straightness table: its value where each point is scanned, times the Jacobian."""
    q = np.linspace(-150, 150, 31)
    (tmp_path / "t.csv").write_text(
        "position_mm,value\n" + "".join(f"{a},{2 + 0.01 * a}\n" for a in q)
    )  # a ramp, which linear interpolation reproduces exactly
    study = with_tolerances('delta23sy = { profile = "table", table = "t.csv" }\ndelta12x = 1\n')
    g = C.ideal_geometry(study.model, study.field_mm)
    cols = C.first_order_columns(study, g)
    i = study.sources.index("delta23sy")
    J = study.model.jacobian(study.field_mm)[:, :, i] * 1e-3  # per um
    scanned_at = -study.field_mm[:, 0]  # the paper machine scans x at q = -x
    np.testing.assert_allclose(cols.offset, J * (2 + 0.01 * scanned_at), rtol=1e-12, atol=1e-18)
    assert "delta23sy" not in cols.names  # a known value, not a random column


# ----------------------------------------------------------------- Monte Carlo vs first order


SMALL = """delta12x = 1
eps12y = 1
eps15x = 2
eps56x = 3
eps34y = 1
delta56z = 2
delta23sx = { band = 0.5, profile = "periodic", period_mm = 10.0 }
delta23sy = { band = 0.3, profile = "polynomial", degree = 3 }
eps23sz = { band = 0.5, profile = "polynomial", degree = 2 }
"""


@pytest.mark.parametrize("model, degree", [("affine", 0), ("similarity", 0), ("polynomial", 2)])
def test_monte_carlo_variance_matches_projected_first_order(with_tolerances, model, degree):
    """Small bands (first order holds), profiles and target noise included; chi-squared."""
    study = with_tolerances(SMALL)
    cal = Calibration(model, degree, DENSE, True, np.array([0.02, 0.02]))
    fit = C.Correction(cal, study.model, study.field_mm)
    space = InputSpace(study)
    n = 8192
    rng = np.random.default_rng(5)
    machines = space.map(rng.random((n, space.dimension)))
    sigma = C.noise_sigma(cal, study.camera)
    noise = rng.normal(size=(2, n, len(DENSE))) * sigma[:, None, None]
    r = C.calibrated_errors(study, fit, machines, noise=noise)
    fo = C.first_order(study, cal)
    expected = fo.variance()
    m = len(study.field_mm)
    alpha = 1e-4 / (2 * m)
    lo, hi = stats.chi2.ppf([alpha / 2, 1 - alpha / 2], n - 1) / (n - 1)
    ratio = r.var(axis=1, ddof=1) / expected
    assert np.all((ratio > lo) & (ratio < hi)), (ratio.min(), ratio.max(), lo, hi)
    assert np.all(np.abs(r.mean(axis=1) - fo.offset) < 5 * np.sqrt(expected / n))


def test_drift_is_not_seen_by_the_calibration(with_tolerances):
    """delta34x is an x offset, which an offset calibration removes; its drift stays."""
    study = with_tolerances("delta34x = 10\n")
    doc = {"calibration": {"model": "offset", "drift": {"delta34x": 4}}}
    cal = parse_calibration("s.toml", doc, study.field_mm, study.tolerances, study.sources)
    fit = C.Correction(cal, study.model, study.field_mm)
    space = InputSpace(study)
    n = 4000
    rng = np.random.default_rng(6)
    machines = space.map(rng.random((n, space.dimension)))
    drift = C.drift_errors(study, cal, rng.random((n, 1)))
    r = C.calibrated_errors(study, fit, machines, drift=drift)
    i = study.sources.index("delta34x")
    np.testing.assert_allclose(r[0], drift[:, i : i + 1] * np.ones(len(study.field_mm)), atol=1e-12)
    assert np.std(drift[:, i]) == pytest.approx(4e-3 / 3, rel=0.05)
    fo = C.first_order(study, cal)
    np.testing.assert_allclose(np.sqrt(fo.variance()[0]), 4e-3 / 3, rtol=1e-9)
    assert fo.columns.names == ["delta34x", "drift.delta34x"]


# ----------------------------------------------------------------- lengths


def lengths_cal(pairs, model="none", target=GRID):
    from tolalloc.study.calibration import Measurand

    return Calibration(model, 0, target, True, np.zeros(2), {}, tuple(
        Measurand(f"m{k}", np.array(p, float)) for k, p in enumerate(pairs)
    ))  # fmt: skip


PAIRS = [[[-90, 0], [90, 0]], [[0, -90], [0, 90]], [[-90, -90], [90, 90]], [[10, -40], [-60, 70]]]


def test_translation_changes_no_length(with_tolerances):
    study = with_tolerances("delta34x = 10\ndelta34y = 10\n")
    cal = lengths_cal(PAIRS)
    pts = cal.measurand_points
    g = C.ideal_geometry(study.model, pts)
    errors = np.zeros((3, len(study.sources)))
    for k, (dx, dy) in enumerate([(0.05, 0.0), (0.0, 0.05), (-0.03, 0.04)]):
        errors[k, study.sources.index("delta34x")] = dx
        errors[k, study.sources.index("delta34y")] = dy
    residual = np.stack(study.model.image_error(errors, pts))
    assert np.abs(residual).max() > 1e-3  # the image did move
    np.testing.assert_allclose(C.length_errors(study.model, cal, g, residual), 0, atol=1e-10)
    lin = C.length_columns(cal, g, np.moveaxis(residual, 1, 2))  # zero up to second order
    assert np.abs(lin).max() < 1e-6


def test_scale_error_changes_a_length_by_s_L(paper):
    cal = lengths_cal(PAIRS)
    pts = cal.measurand_points
    g = C.ideal_geometry(paper.model, pts)
    s = np.array([1e-4, -3e-4, 2e-3])
    scaled = [ideal_image(paper, (1 + si) * pts) for si in s]
    residual = np.stack([np.stack([im[:, 0], im[:, 1]]) for im in scaled], axis=1)
    residual = residual - ideal_image(paper, pts).T[:, None, :]
    L = np.array([np.hypot(*np.subtract(*p)) for p in PAIRS])
    got = C.length_errors(paper.model, cal, g, residual)
    np.testing.assert_allclose(got, s[:, None] * L, rtol=1e-9)
    # First order: the object-coordinate scale field s (X, Y) gives s L exactly.
    lin = np.stack(
        [s[None, :] * pts[:, :1], s[None, :] * pts[:, 1:] * fd_slope(paper, pts)[:, None]]
    )
    np.testing.assert_allclose(C.length_columns(cal, g, lin), (s[:, None] * L).T, rtol=1e-6)


def _inverse_y(study, x, y_img):
    """Object y of an ideal image y, by bracketing root finding."""
    return optimize.brentq(
        lambda Y: ideal_image(study, [[x, Y]])[0, 1] - y_img, -400, 400, xtol=1e-13
    )


@pytest.mark.parametrize("model", ["none", "offset", "affine"])
def test_length_stack_equals_independent_first_order(with_tolerances, model):
    """Central differences of the exact pipeline, with an own fit and inverse camera map."""
    body = "delta12x = 10\neps12z = 10\neps15x = 20\neps56x = 30\neps34y = 10\ndelta56z = 20\n"
    study = with_tolerances(body)
    pairs = PAIRS[1:] + [[[-80, 60], [40, -20]]]  # asymmetric pairs see the tilts too
    cal = lengths_cal(pairs, model)
    pts = cal.measurand_points
    degree = {"none": -1, "offset": 0, "affine": 1}[model]
    A = monomials(ideal_image(study, GRID), max(degree, 0))
    B = monomials(ideal_image(study, pts), max(degree, 0))
    k = len(pairs)
    h = 1e-5  # mm or rad

    def lengths(errors):
        eT = np.stack(study.model.image_error(errors[None], GRID))[:, 0]
        eF = np.stack(study.model.image_error(errors[None], pts))[:, 0]
        if degree >= 0:
            eF = np.stack([eF[d] - B @ np.linalg.lstsq(A, eT[d], rcond=None)[0] for d in range(2)])
        img = ideal_image(study, pts) + eF.T
        P = np.array([[x, _inverse_y(study, x, y)] for x, y in img])
        return np.linalg.norm(P[k:] - P[:k], axis=1)

    names = [n for n in study.sources if n in study.tolerances]
    D = np.zeros((k, len(names)))
    for c, name in enumerate(names):
        e = np.zeros(len(study.sources))
        e[study.sources.index(name)] = h
        D[:, c] = (lengths(e) - lengths(-e)) / (2 * h)  # object mm per mm or rad
    scale = np.array([study.scale[study.sources.index(n)] for n in names])
    half = np.array([study.tolerances[n].half_width for n in names])
    expected = np.sqrt(((D * scale * half) ** 2).sum(axis=1))

    fit = C.Correction(cal, study.model, pts)
    fo = C.first_order(study, cal, pts, fit)
    L = C.length_columns(cal, fit.judged, fo.R)  # (k, K) object mm per drawing unit
    assert fo.columns.names == names
    np.testing.assert_allclose(L / scale, D, rtol=1e-5, atol=1e-7)
    got = np.sqrt(np.einsum("kc,cd,kd->k", L, fo.columns.band, L))
    np.testing.assert_allclose(got, expected, rtol=1e-4)
    assert expected.min() > 1e-6
    np.testing.assert_allclose(C.length_stacks(study, cal), 1e3 * expected, rtol=1e-4)


def test_length_noise_matches_monte_carlo(with_tolerances):
    """Target noise alone on a perfect machine: exact lengths' spread against the stack."""
    study = with_tolerances("delta12x = 1\n")
    pairs = PAIRS + [[[-80, 60], [40, -20]]]
    cal = lengths_cal(pairs, "affine")
    cal = Calibration("affine", 0, GRID, True, np.array([0.3, 0.2]), {}, cal.measurands)
    pts = cal.measurand_points
    fit = C.Correction(cal, study.model, pts)
    n = 20000
    rng = np.random.default_rng(7)
    sigma = np.array([0.3 * study.camera.scan_pitch_mm, 0.2 * study.camera.pixel_pitch_mm])
    noise = rng.normal(size=(2, n, len(GRID))) * sigma[:, None, None]
    from tolalloc.analysis.sampling import Machines

    r = C.calibrated_errors(
        study, fit, Machines(np.zeros((n, len(study.sources))), None), noise=noise
    )
    got = C.length_errors(study.model, cal, fit.judged, r) * 1e3  # um
    expected = C.length_stacks(study, cal) / 3.0  # the stack is 3 sigma, no mean shift
    alpha = 1e-4 / len(pairs)
    lo, hi = stats.chi2.ppf([alpha / 2, 1 - alpha / 2], n - 1) / (n - 1)
    ratio = got.var(axis=0, ddof=1) / expected**2
    assert np.all((ratio > lo) & (ratio < hi)), ratio


def test_inspection_errors_split_field_and_lengths(with_tolerances):
    """The engine's entry point: field pixels and lengths from one fit, reproducible."""
    study = with_tolerances("delta12x = 10\neps56x = 30\ndelta56z = 20\n")
    doc = {
        "calibration": {"model": "affine", "target_noise_px": 0.05, "drift": {"delta34y": 3}},
        "measurand": [{"name": "a", "points": [[-90, 0], [92.5, 0]]}],
    }
    cal = parse_calibration("s.toml", doc, study.field_mm, study.tolerances, study.sources)
    space = InputSpace(study)

    def run(seed):
        rng = np.random.default_rng(seed)
        machines = space.map(rng.random((50, space.dimension)))
        return C.inspection_errors(study, machines, rng, cal)

    px, um = run(1)
    assert px.shape == (2, 50, len(study.field_mm)) and um.shape == (50, 1)
    px2, um2 = run(1)
    assert np.array_equal(px, px2) and np.array_equal(um, um2)
    # The field share equals a direct computation with the same draws.
    rng = np.random.default_rng(1)
    machines = space.map(rng.random((50, space.dimension)))
    drift = C.drift_errors(study, cal, rng.random((50, 1)))
    fit = C.Correction(cal, study.model, study.field_mm)
    p = fit.solve.shape[0]
    fit_noise = rng.standard_normal((50, p)) @ fit.noise_factor(C.noise_sigma(cal, study.camera))
    direct = C.calibrated_pixel_errors(study, fit, machines, drift, fit_noise=fit_noise)
    np.testing.assert_allclose(px, direct, rtol=1e-9, atol=1e-12)
    assert np.abs(um).max() > 0


def test_inspection_errors_without_measurands_have_no_lengths(with_tolerances):
    """No measurands: an (n, 0) array of lengths, and the field's pixels as with them."""
    study = with_tolerances("delta12x = 10\neps56x = 30\n")
    doc = {"calibration": {"model": "affine", "target_noise_px": 0.05}}
    cal = parse_calibration("s.toml", doc, study.field_mm, study.tolerances, study.sources)
    space = InputSpace(study)
    rng = np.random.default_rng(6)
    machines = space.map(rng.random((20, space.dimension)))
    px, um = C.inspection_errors(study, machines, rng, cal)
    assert um.shape == (20, 0) and um.dtype == float
    rng = np.random.default_rng(6)
    machines = space.map(rng.random((20, space.dimension)))
    fit = C.Correction(cal, study.model, study.field_mm)
    fit_noise = rng.standard_normal((20, fit.solve.shape[0])) @ fit.noise_factor(
        C.noise_sigma(cal, study.camera)
    )
    direct = C.calibrated_pixel_errors(study, fit, machines, fit_noise=fit_noise)
    np.testing.assert_allclose(px, direct, rtol=1e-9, atol=1e-12)


def test_surrogate_terms_add_up_to_the_variance(with_tolerances):
    study = with_tolerances(SMALL)
    cal = Calibration("affine", 0, DENSE, True, np.array([0.02, 0.03]))
    fo = C.first_order(study, cal)
    free = ["delta12x", "eps15x", "eps56x"]
    A, fixed, mean = C.surrogate_terms(study, fo, free)
    sigma = np.array([study.tolerances[s].half_width / 3 for s in free])
    total = np.sum((A * sigma) ** 2, axis=1) + fixed
    pitch = np.array([study.camera.scan_pitch_mm, study.camera.pixel_pitch_mm])
    expected = (fo.variance() / pitch[:, None] ** 2).reshape(-1)
    np.testing.assert_allclose(total, expected, rtol=1e-10)
    assert np.all(fixed > 0) and np.any(fixed < 0.99 * expected)


def test_uncalibrated_stacks_are_todays_stacks(with_tolerances):
    """model = none: the first order with profiles expanded gives the raw stacks back."""
    from tolalloc.analysis.stacks import stacks

    body = (
        'delta12x = { band = 10, shift = 2 }\neps15x = { band = 20, distribution = "uniform" }\n'
        "eps56x = 30\ndelta56z = 20\n" + LEAD
    )
    study = with_tolerances(body)
    fo = C.first_order(study, Calibration())
    got = {k: C.to_pixels(study, v) for k, v in fo.stacks().items()}
    old = stacks(study)
    for key in ("wc", "rss", "bender"):
        np.testing.assert_allclose(got[key], old[f"{key}_px"], rtol=1e-10, err_msg=key)


def test_operator_and_deterministic_noise_are_the_hat_matrix(with_tolerances):
    """G = B (A^T A)^-1 A^T per direction; a given noise n on a perfect machine leaves -G n."""
    study = with_tolerances("delta12x = 1\n")
    cal = Calibration("affine", 0, GRID)
    fit = C.Correction(cal, study.model, study.field_mm)
    A = monomials(ideal_image(study, GRID), 1)
    B = monomials(ideal_image(study, study.field_mm), 1)
    H = B @ np.linalg.solve(A.T @ A, A.T)  # (mf, mt)
    G = fit.operator
    assert G.shape == (2, len(study.field_mm), 2, len(GRID))
    for d in range(2):
        np.testing.assert_allclose(G[d, :, d, :], H, atol=1e-12)
    assert np.abs(G[0, :, 1, :]).max() < 1e-12
    from tolalloc.analysis.sampling import Machines

    n = np.random.default_rng(8).normal(size=(2, 3, len(GRID))) * 1e-3
    r = C.calibrated_errors(study, fit, Machines(np.zeros((3, len(study.sources))), None), noise=n)
    np.testing.assert_allclose(r, -np.einsum("ft,dnt->dnf", H, n), atol=1e-15)
    # In pixels: x over the scan pitch, y over the pixel pitch.
    px = C.calibrated_pixel_errors(
        study, fit, Machines(np.zeros((3, len(study.sources))), None), noise=n
    )
    pitch = np.array([study.camera.scan_pitch_mm, study.camera.pixel_pitch_mm])
    np.testing.assert_allclose(
        px, -np.einsum("ft,dnt->dnf", H, n) / pitch[:, None, None], atol=1e-12
    )
    with pytest.raises(ValueError, match="not both"):  # the same noise counted twice
        C.calibrated_errors(
            study, fit, Machines(np.zeros((3, len(study.sources))), None), noise=n,
            fit_noise=np.zeros((3, fit.solve.shape[0])),
        )  # fmt: skip


def test_removed_share(with_tolerances):
    """Raw sensitivities are the sensitivity table's; an offset removes a shift, not a scale."""
    from tolalloc.analysis.sensitivity import sensitivity_table

    study = with_tolerances("delta12x = 10\ndelta34y = 10\neps56x = 30\ndelta56z = 20\n")
    raw, calibrated, removed, names = C.removed_share(study, Calibration("offset", 0, GRID))
    table = sensitivity_table(study).set_index(["name", "direction"])
    for k, name in enumerate(names):
        for d, direction in enumerate("xy"):
            expected = table.loc[(name, direction), "max_abs_px"]
            assert raw[d, k] == pytest.approx(expected, rel=1e-9)
    k = names.index("delta12x")
    assert removed[0, k] == pytest.approx(100.0)  # an x offset: all gone
    k = names.index("delta34y")  # a y shift, in image mm not quite constant (distortion)
    assert 90 < removed[1, k] < 100
    k = names.index("delta56z")  # a y scale about the centre: an offset removes nothing
    assert removed[1, k] == pytest.approx(0.0, abs=1e-6)


def test_with_model_takes_the_study_file_s_polynomial_degrees(paper):
    """The API checks a polynomial's degree as the loader does (2 to 8), naming the argument."""
    from tolalloc.errors import ParameterError
    from tolalloc.study.calibration import MAX_DEGREE

    assert MAX_DEGREE == 8
    assert paper.with_calibration("polynomial", 2).calibration.degree == 2
    for bad in (1, 9, 10, 2.0):
        with pytest.raises(ParameterError, match="degree 2 to 8") as info:
            paper.with_calibration("polynomial", bad)
        assert info.value.parameter == "degree"
