"""The allocation surrogate over a subset of rows against independent expectations:
the rows it starts with, the full problem over every row solved here, the edge of
infeasibility, and the solver's attempts."""

from __future__ import annotations

import warnings

import cvxpy as cp
import numpy as np
import pytest

import tolalloc
from tolalloc.analysis import surrogate as surrogate_module
from tolalloc.analysis.surrogate import Stackup, Surrogate
from tolalloc.errors import InfeasibleBudget, NumericalError

BUDGETS = [(2.0, 2.6), (3.0, 1.6), (1.7, 1.7)]


@pytest.fixture(scope="module")
def shifted(tmp_path_factory):
    """The paper study with mean shifts (delta12x, delta12y) and a fixed value (eps12y): every
    row has a mean term, and the current bands (10, 20, 30) are not 1."""
    from conftest import PAPER

    text = PAPER.read_text()
    for old, new in [
        ("delta12x = 10\n", "delta12x = { band = 10, shift = 3.0 }\n"),
        ("delta12y = 10\n", "delta12y = { band = 10, shift = -2.0 }\n"),
        ("eps12y = 10\n", "eps12y = { value = 4.0 }\n"),
    ]:
        assert old in text
        text = text.replace(old, new)
    path = tmp_path_factory.mktemp("shifted") / "shifted.toml"
    path.write_text(text)
    return tolalloc.load_study(path)


def _stacks(s: Stackup, T):
    """The stack of every row, px, from the surrogate's formula (module docstring)."""
    if s.method == "rss":
        return np.sqrt(np.sum((s.G * T) ** 2, axis=1) + np.sum(s.locked_px**2, axis=1)) + s.mean
    return np.abs(s.G) @ T + s.locked_px.sum(axis=1) + s.mean


def _every_row(s: Stackup, budget):
    """The cheapest bands meeting the budget at every row: one constraint per row,
    written here from the docstring's rows, in the bands over their current values."""
    T0 = s.current
    x = cp.Variable(len(s.free))
    cons = [x >= s.lower / T0, x <= s.upper / T0]
    for r in range(len(s.direction)):
        room = budget[s.direction[r]] - s.mean[r]
        terms = cp.multiply(s.G[r] * T0, x)
        if s.method == "rss":
            cons.append(cp.norm(cp.hstack([terms, s.locked_px[r]]), 2) <= room)
        else:
            cons.append(cp.sum(terms) + s.locked_px[r].sum() <= room)
    cost = sum(s.study.cost_of(n).expression(x[i], T0[i]) for i, n in enumerate(s.free))
    problem = cp.Problem(cp.Minimize(cost), cons)
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10)
    assert problem.status == cp.OPTIMAL
    return np.clip(x.value * T0, s.lower, s.upper), problem.value


@pytest.mark.parametrize("method", ["rss", "wc"])
def test_the_start_rows_are_the_largest_stacks_at_three_band_sets(shifted, method):
    """START_ROWS rows per direction at each of the current, lower and upper bands
    (ties to the first row), no others."""
    s = Stackup.of(shifted, method, 3.0)
    want = set()
    for T in (s.current, s.lower, s.upper):
        stack = _stacks(s, T)
        for d in (0, 1):
            rows = [r for r in range(len(stack)) if s.direction[r] == d]
            rows.sort(key=lambda r: (-round(stack[r], 9), r))
            want |= set(rows[: surrogate_module.START_ROWS])
    sur = Surrogate(s)
    assert sur.rows.dtype == bool and sur.rows.shape == (len(s.direction),)
    assert set(np.flatnonzero(sur.rows)) == want
    assert len(sur.constraints[0].args[0].shape) == 1 and sur.constraints[0].shape == (len(want),)


@pytest.mark.parametrize("method", ["rss", "wc"])
@pytest.mark.parametrize("start_rows", [1, 4])
def test_few_rows_give_the_optimum_over_every_row(shifted, method, start_rows, monkeypatch):
    """Re-solved at several budgets (x and y apart), the bands are those of the problem
    over every row, and every row meets its budget (one left out to 1e-9 of it)."""
    monkeypatch.setattr(surrogate_module, "START_ROWS", start_rows)
    s = Stackup.of(shifted, method, 3.0)
    assert s.mean.min() > 0.05  # the shifts and the fixed value reach every row
    sur = Surrogate(s)
    started = sur.rows.copy()
    for budget in BUDGETS:
        T = sur.solve(budget)
        want, cost = _every_row(s, budget)
        np.testing.assert_allclose(T, want, rtol=2e-5)
        # Within the bounds exactly (WC: Clarabel ends 6e-11 under a binding min).
        assert np.all(T >= s.lower) and np.all(T <= s.upper)
        assert sum(
            shifted.cost_of(n).value(t) for n, t in zip(s.free, T, strict=True)
        ) == pytest.approx(cost, rel=1e-6)
        limit = np.asarray(budget)[s.direction]
        stack = _stacks(s, T)
        assert np.all(stack <= limit * (1 + 1e-7))
        assert np.all(stack[~sur.rows] <= limit[~sur.rows] * (1 + 1e-9))  # VIOLATION
    assert np.all(sur.rows[started])  # rows only grow
    if start_rows == 1 and method == "rss":  # (one worst-case corner binds: nothing to add)
        assert sur.rows.sum() > started.sum()  # some binding row had been left out


@pytest.mark.parametrize("method", ["rss", "wc"])
def test_the_edge_of_infeasibility_is_the_stack_at_the_lower_bounds(shifted, method):
    """A budget a tenth of a pixel under the largest stack at the lower bounds is
    infeasible; the budget equal to it is met (by the lower bounds only)."""
    s = Stackup.of(shifted, method, 3.0)
    low = _stacks(s, s.lower)
    edge = np.array([low[s.direction == d].max() for d in (0, 1)])
    with pytest.raises(InfeasibleBudget, match="no allocation within the bounds"):
        Surrogate(s).solve((edge[0] - 0.1, 10.0))
    with pytest.raises(InfeasibleBudget):
        Surrogate(s).solve((10.0, edge[1] - 0.1))
    try:
        T = Surrogate(s).solve((edge[0], 10.0))
    except NumericalError:  # a one-point feasible set may defeat the solver, but it is feasible
        return
    assert np.all(_stacks(s, T)[s.direction == 0] <= edge[0] * (1 + 1e-6))


def _one_point(with_tolerances):
    from test_allocation import linear_study

    return Surrogate(Stackup.of(linear_study(with_tolerances, "spotts", 2.0), "rss", 3.0))


def test_only_the_inaccurate_warning_is_silenced_and_the_next_attempt_is_taken(
    with_tolerances, monkeypatch
):
    """A first attempt that ends inaccurate with cvxpy's warning is retried quietly;
    other warnings are let through; the solve is Clarabel's, with each attempt's options."""
    sur = _one_point(with_tolerances)
    real, calls = sur.problem.solve, []

    def flaky(**options):
        calls.append(options)
        if len(calls) == 1:
            warnings.warn(
                "Solution may be inaccurate. Try another solver", UserWarning, stacklevel=1
            )
            warnings.warn("something else", UserWarning, stacklevel=1)
            real(**options)
            sur.problem._status = cp.OPTIMAL_INACCURATE
            return None
        return real(**options)

    monkeypatch.setattr(sur.problem, "solve", flaky)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        T = sur.solve((0.8, 0.8))
    assert [str(w.message) for w in seen] == ["something else"]
    assert [c["solver"] for c in calls] == [cp.CLARABEL, cp.CLARABEL]
    assert [{k: v for k, v in c.items() if k != "solver"} for c in calls] == list(
        surrogate_module.SOLVER_ATTEMPTS[:2]
    )
    assert np.all(T > 0) and sur.problem.status == cp.OPTIMAL


def test_a_solver_that_never_gets_there_names_the_last_status(with_tolerances, monkeypatch):
    """Every attempt inaccurate: a NumericalError naming that status, after all three."""
    sur = _one_point(with_tolerances)
    calls = []

    def inaccurate(**options):
        calls.append(options)
        sur.problem._status = cp.OPTIMAL_INACCURATE

    monkeypatch.setattr(sur.problem, "solve", inaccurate)
    with pytest.raises(NumericalError, match="the solver returned 'optimal_inaccurate'") as err:
        sur.solve((0.8, 0.8))
    assert err.value.__cause__ is None and len(calls) == 3
