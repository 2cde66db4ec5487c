"""The faster paths give the numbers of the plain ones: the fold against
numpy's reductions, the surrogate over a few rows against the full problem, the
shared inverse CDF against scipy per source, the kept ideal image against a
fresh model, and block threads that do not split their kernels again."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
from conftest import PAPER
from scipy import stats

from tolalloc.analysis import surrogate as surrogate_module
from tolalloc.analysis.backends import LocalBackend
from tolalloc.analysis.folding import fold
from tolalloc.analysis.sampling import space_for
from tolalloc.analysis.surrogate import Stackup, Surrogate
from tolalloc.study.loader import load_study


@pytest.mark.parametrize("shape", [(2, 2048, 132), (2, 1, 5), (3, 700, 1), (2, 33, 17)])
def test_fold_is_numpys_reductions_bit_for_bit(shape):
    rng = np.random.default_rng(sum(shape))
    # Offsets and scales of many magnitudes: summation order would show in the last bits.
    err = rng.normal(size=shape) * 10.0 ** rng.integers(-4, 4, shape[2]) + rng.normal(size=shape[2])
    worst, mean, m2 = fold(err)
    n = shape[1]
    # Sums machine after machine (cumsum is sequential), as numpy's reductions take them
    # over a non-contiguous axis: the Monte Carlo's numbers before the fold, for m > 1.
    want_mean = np.cumsum(err, axis=1)[:, -1] / n
    want_m2 = np.cumsum((err - want_mean[:, None, :]) ** 2, axis=1)[:, -1]
    np.testing.assert_array_equal(worst, np.abs(err).max(axis=2))
    np.testing.assert_array_equal(mean, want_mean.T)
    np.testing.assert_array_equal(m2, want_m2.T)
    if shape[2] > 1:
        np.testing.assert_array_equal(mean, err.mean(axis=1).T)


def test_fold_takes_strided_input_and_flags_nan_per_machine():
    rng = np.random.default_rng(1)
    err = rng.normal(size=(2, 50, 40))[:, ::2, ::3]  # not contiguous
    err[1, 7, 4] = np.nan
    worst, _, _ = fold(err)
    assert np.isnan(worst[1, 7]) and np.isfinite(np.delete(worst[1], 7)).all()
    np.testing.assert_array_equal(worst[0], np.abs(err[0]).max(axis=1))


def test_moments_do_not_depend_on_runs_of_one_point(paper):
    """numpy sums a contiguous axis pairwise, so a run of one field point (the last of
    an uneven split) once had other bits than the same point in a longer run."""
    from tolalloc.analysis.montecarlo import simulate_block

    space = space_for(paper)
    whole = simulate_block(paper, space, 3, 0, 300)
    for points in (1, 5):
        runs = simulate_block(paper, space, 3, 0, 300, points)
        np.testing.assert_array_equal(runs.moments.mean, whole.moments.mean)
        np.testing.assert_array_equal(runs.moments.m2, whole.moments.m2)
        np.testing.assert_array_equal(runs.max, whole.max)


def _full_problem(s: Stackup, budget):
    """Every row of the stack in one problem (what the surrogate solved before it
    started from a few rows), in the same scaled variables."""
    x = cp.Variable(len(s.free))
    T0 = s.current
    rhs = np.asarray(budget)[s.direction] - s.mean
    if s.method == "rss":
        lhs = cp.norm(cp.hstack([(s.G * T0) @ cp.diag(x), s.spread[:, None]]), 2, axis=1)
    else:
        lhs = (s.G * T0) @ x + s.spread
    cost = sum(s.study.cost_of(n).expression(x[i], T0[i]) for i, n in enumerate(s.free))
    cons = [lhs <= rhs, x >= s.lower / T0, x <= s.upper / T0]
    tight = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10}
    cp.Problem(cp.Minimize(cost), cons).solve(solver=cp.CLARABEL, **tight)
    return np.clip(x.value * T0, s.lower, s.upper)


@pytest.mark.parametrize("method", ["rss", "wc"])
@pytest.mark.parametrize("start_rows", [1, surrogate_module.START_ROWS])
def test_surrogate_over_few_rows_is_the_full_optimum(paper, method, start_rows, monkeypatch):
    monkeypatch.setattr(surrogate_module, "START_ROWS", start_rows)
    stack = Stackup.of(paper, method, 3.0)
    sur = Surrogate(stack)
    started = int(sur.rows.sum())
    for budget in [(2.0, 2.0), (1.4, 2.6), (3.0, 1.2)]:
        T = sur.solve(budget)
        np.testing.assert_allclose(T, _full_problem(stack, budget), rtol=2e-5)
        # Every row, in the problem or not, meets its budget.
        assert np.all(stack.slack(T, budget) <= 1e-7 * np.asarray(budget)[stack.direction])
    assert started <= 6 * start_rows < len(stack.direction)
    if start_rows == 1 and method == "rss":  # (a worst case binds at one corner)
        assert sur.rows.sum() > started  # rows were added and the problem solved again


def test_shared_inverse_cdf_draws_each_source_as_scipy_alone(paper):
    space = space_for(paper)
    u = np.random.default_rng(5).random((300, space.dimension))
    machines = space.map(u)
    checked = 0
    for i, name in enumerate(paper.sources):
        tol = paper.tolerances.get(name)
        if tol is None or tol.profile != "constant" or tol.distribution != "normal":
            continue
        if name in paper.chain.rail_joint.sources:  # these ride with the rail's profiles
            continue
        col = space.names.index(name)
        dist = stats.norm(loc=tol.process_mean, scale=tol.half_width / tol.coverage)
        want = dist.ppf(np.clip(u[:, col], 2.0**-53, 1 - 2.0**-53)) * paper.scale[i]
        np.testing.assert_array_equal(machines.errors[:, i], want, err_msg=name)
        checked += 1
    assert checked >= 20  # sources share a distribution in threes and more


def test_the_kept_ideal_image_follows_the_points_not_the_array():
    model = load_study(PAPER).model
    E = np.random.default_rng(2).normal(size=(4, len(model.sources))) * 1e-3
    P = np.array([[0.0, 0.0], [10.0, -20.0], [-30.0, 40.0]])
    model.image_error(E, P)
    P[1] = [55.0, 5.0]  # the same array, other points
    fresh = load_study(PAPER).model
    for got, want in zip(model.image_error(E, P), fresh.image_error(E, P), strict=True):
        np.testing.assert_array_equal(got, want)


def _numba_threads(study, k):
    import numba

    return numba.get_num_threads()


def test_block_threads_run_their_kernels_on_one_thread(paper):
    import numba

    before = numba.get_num_threads()
    got = list(LocalBackend(2).map(_numba_threads, paper, [(k,) for k in range(6)]))
    assert got == [1] * 6
    assert numba.get_num_threads() == before  # the caller's setting is its own


@pytest.mark.parametrize("degree", [2, 3, 5])
def test_polynomial_covariance_is_that_of_the_samplers_curves(degree):
    """The calibration's covariance of a polynomial profile's Legendre coefficients, from
    the single-source path, against the sampler's grouped path (same bits) and against
    curves scaled here on a dense grid (extrema to about 1e-8 of the span)."""
    from numpy.polynomial import legendre

    from tolalloc.analysis.calibration import POLY_MOMENT_SAMPLES, polynomial_covariance
    from tolalloc.analysis.sampling import _scaled_curves
    from tolalloc.study.types import Tolerance

    half = 2.5
    cov = polynomial_covariance(degree, half)
    tol = Tolerance("p", -half, half, "uniform", profile="polynomial", degree=degree)
    u = np.random.default_rng(20250101).random((POLY_MOMENT_SAMPLES, degree + 1))
    C = _scaled_curves([(0, 0, tol)], u)[0]
    np.testing.assert_array_equal(cov, C @ C.T / POLY_MOMENT_SAMPLES)
    s, k = np.linspace(-1.0, 1.0, 20_001), 300
    coef = np.vstack([np.zeros(len(u)), 2.0 * u[:, 1:].T - 1.0])
    values = legendre.legval(s, coef[:, :k])  # (k, len(s)): the first k curves
    lo, hi = values.min(axis=1), values.max(axis=1)
    gain = 2.0 * half * u[:k, 0] / (hi - lo)
    mine = coef[:, :k] * gain
    mine[0] = -gain * 0.5 * (hi + lo)
    np.testing.assert_allclose(mine, C[:, :k], rtol=1e-6, atol=1e-8 * half)


@pytest.mark.parametrize("shape", [(2, 2048, 138, 6), (2, 5, 3, 1), (2, 40, 7, 12)])
def test_the_correction_is_numpys_parameter_by_parameter_bit_for_bit(shape):
    from tolalloc.analysis.folding import subtract_correction

    D, n, b, p = shape
    rng = np.random.default_rng(sum(shape))
    e = rng.normal(size=(D, n, b)) * 10.0 ** rng.integers(-3, 3, b)
    theta, apply = rng.normal(size=(n, p)), rng.normal(size=(D, b, p)) * 1e-2
    want = e.copy()
    for k in range(p):  # what the calibrated Monte Carlo did before, one temporary each
        want -= theta[None, :, k, None] * apply[:, None, :, k]
    got = e.copy()
    assert subtract_correction(got, theta, apply) is got
    np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="^e must be a C-contiguous float64 array$"):
        subtract_correction(e[:, ::2], theta[::2], apply)


def test_image_error_array_is_the_stacked_image_error(paper):
    space = space_for(paper)
    machines = space.map(np.random.default_rng(4).random((50, space.dimension)))
    P = paper.field_mm[::7]
    for rail in (machines.rail, None):
        got = paper.model.image_error_array(machines.errors, P, rail)
        np.testing.assert_array_equal(
            got, np.stack(paper.model.image_error(machines.errors, P, rail))
        )


def test_the_error_free_image_is_kept_for_four_fields(monkeypatch):
    """A calibrated block asks for its target's and its judged points' images in turn:
    the last four fields are kept (the last one whatever its size, the others only up
    to KEPT_POINTS points), so each is computed once."""
    from tolalloc.model import error_model

    model = load_study(PAPER).model
    computed = []
    image = type(model).image

    def counting(self, errors, points, rail=None):
        computed.append(len(points))
        return image(self, errors, points, rail)

    monkeypatch.setattr(type(model), "image", counting)
    rng = np.random.default_rng(3)
    fields = [rng.uniform(-100, 100, (k + 2, 2)) for k in range(5)]
    E = np.zeros((2, len(model.sources)))
    for _ in range(3):  # four fields in turn: each computed once
        for P in fields[:4]:
            model.image_error(E, P)
    assert computed == [2, 3, 4, 5]
    computed.clear()
    for _ in range(2):  # five in turn: the fifth evicts the least recently used, and so on
        for P in fields:
            model.image_error(E, P)
    assert computed == [6, 2, 3, 4, 5, 6]
    computed.clear()
    at_limit = rng.uniform(-100, 100, (error_model.KEPT_POINTS, 2))
    above = rng.uniform(-100, 100, (error_model.KEPT_POINTS + 1, 2))
    for k, big in enumerate((at_limit, above)):
        for P in (big, rng.uniform(-100, 100, (7 + k, 2)), big):  # a new field after it
            model.image_error(E, P)
    # At the limit it stays beside the next field; one point more and it is computed again.
    assert computed == [len(at_limit), 7, len(above), 8, len(above)]
    computed.clear()
    fresh = [rng.uniform(-100, 100, (20 + k, 2)) for k in range(5)]
    for P in (*fresh[:4], fresh[0], fresh[4], fresh[0], fresh[1]):
        model.image_error(E, P)
    # The least recently used goes: the first field, used again, outlives the second.
    assert computed == [20, 21, 22, 23, 24, 21]


def test_the_profile_path_keeps_its_helper_threads():
    """Calls on two threads reuse one pool of helper threads (a pool started for every call
    cost more than the kernel of a small block), and a call wanting more makes a larger one."""
    import numba

    from tolalloc.model import error_model

    study = load_study(PAPER)
    space = space_for(study)
    machines = space.map(np.random.default_rng(5).random((200, space.dimension)))
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        if numba.get_num_threads() < 2:
            pytest.skip("one thread: no helper threads")
        study.model.image_error(machines.errors, study.field_mm, machines.rail)
        pool = error_model._POOL[0][2]
        study.model.image_error(machines.errors, study.field_mm, machines.rail)
        assert error_model._POOL[0][2] is pool
        assert error_model._helpers(1) is pool  # fewer wanted: the same pool
        assert error_model._helpers(3) is not pool  # more: a larger one
        assert error_model._helpers(3) is error_model._helpers(2)
    finally:
        numba.set_num_threads(before)


def test_an_error_in_the_calling_threads_range_waits_for_the_helpers(monkeypatch):
    """When the calling thread's range raises, the error reaches the caller only after
    every helper range has ended: no thread writes into the outputs afterwards."""
    import threading
    import time

    import numba

    from tolalloc.model import kernels

    study = load_study(PAPER)
    space = space_for(study)
    machines = space.map(np.random.default_rng(5).random((200, space.dimension)))
    caller, ended = threading.get_ident(), []

    def kernel(errors, chain, img, rail, passes, start, stop, out_x, out_y, unsolved, *flags):
        if threading.get_ident() == caller:
            raise RuntimeError("range failed")
        time.sleep(0.3)
        ended.append(start)

    before = numba.get_num_threads()
    try:
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        if numba.get_num_threads() < 2:
            pytest.skip("one thread: no helper threads")
        monkeypatch.setattr(kernels, "profile_image_error", kernel)
        with pytest.raises(RuntimeError, match="range failed"):
            study.model.image_error(machines.errors, study.field_mm, machines.rail)
        assert ended == [100]  # the helper's range, ended before the error came back
    finally:
        numba.set_num_threads(before)
