"""Rounding to the drawing steps: the grid of drawn values, and the greedy repair
against a brute-force enumeration of every rounding (each band one step down or up)."""

from __future__ import annotations

import itertools

import cvxpy as cp
import numpy as np
import pytest
from test_allocation import B_COST, linear_study

from tolalloc.analysis.allocation import _costs, _excess, _grids
from tolalloc.analysis.rounding import Grid, repair, round_down
from tolalloc.analysis.surrogate import Stackup, Surrogate
from tolalloc.study.loader import AllocationSettings

STEP = AllocationSettings(step_linear=0.5, step_angular=2.0)
R10 = AllocationSettings(series="R10")

#: The greedy's cost over the enumerated optimum, at worst, over the random cases below
#: (measured: 1.018 over 270 cases of 2 to 6 bands; it is cheaper than the enumeration
#: in about a quarter of them, as it may move a band more than one step).
FACTOR = 1.03


def test_the_grid_of_a_step_within_bounds():
    g = Grid("linear", STEP, 0.7, 4.2)  # the values 0.7 (its min, off the step), 1.0 .. 4.0
    assert [g.floor(t) for t in (0.6, 0.7, 0.9, 1.0, 2.74, 4.2, 9.0)] == [
        None,
        0.7,
        0.7,
        1.0,
        2.5,
        4.0,
        4.0,
    ]
    assert [g.ceil(t) for t in (0.1, 0.7, 0.71, 2.5, 2.51, 3.99, 4.1)] == [
        0.7,
        0.7,
        1.0,
        2.5,
        3.0,
        4.0,
        None,
    ]
    assert [g.nearest(t) for t in (0.1, 0.8, 0.9, 2.74, 2.75, 2.76, 9.0)] == [
        0.7,
        0.7,  # 0.1 from 0.7, 0.2 from 1.0
        1.0,
        2.5,
        2.5,  # a tie goes to the tighter band
        3.0,
        4.0,
    ]
    assert [g.below(v) for v in (0.7, 1.0, 1.5, 4.0)] == [None, 0.7, 1.0, 3.5]
    assert [g.above(v) for v in (0.7, 1.0, 3.5, 4.0)] == [1.0, 1.5, 4.0, None]
    assert g.top() == 4.0
    assert [g.holds(v) for v in (0.7, 1.0, 2.5, 2.6, 4.0, 4.5, 0.5)] == [
        True,
        True,
        True,
        False,
        True,
        False,
        False,
    ]


def test_the_grid_takes_a_hair_as_on_the_step_and_the_kind_s_step():
    g = Grid("angular", STEP, 2.0, 40.0)  # angular step 2
    assert g.floor(6.0 * (1 - 1e-9)) == 6.0 and g.ceil(6.0 * (1 + 1e-9)) == 6.0
    assert g.nearest(6.9) == 6.0 and g.nearest(7.1) == 8.0
    assert g.below(6.0) == 4.0 and g.above(6.0) == 8.0 and g.holds(6.0 * (1 + 1e-11))
    fine = Grid("linear", AllocationSettings(step_linear=0.01), 0.01, 100.0)
    assert repr(fine.nearest(12.0349)) == "12.03" and repr(fine.above(12.03)) == "12.04"


def test_the_grid_of_a_series_rounds_by_ratio():
    g = Grid("linear", R10, 0.05, 1000.0)
    assert g.floor(2.2) == 2.0 and g.ceil(2.2) == 2.5
    assert g.nearest(2.2) == 2.0  # 2.2 / 2 = 1.10 < 2.5 / 2.2 = 1.14
    assert g.nearest(2.24) == 2.5  # 2.24 / 2 = 1.120 > 2.5 / 2.24 = 1.116, though 0.24 < 0.26
    assert g.below(1.0) == 0.8 and g.above(8.0) == 10.0 and g.above(100.0) == 125.0
    assert g.holds(3.15) and not g.holds(3.0) and g.top() == 1000.0
    assert Grid("linear", R10, 0.05, 900.0).top() == 800.0


def _random_problem(rng):
    """Bands, rows, costs B_i / T^k and a budget; the continuous optimum by an
    independent cvxpy solve (not the allocation's surrogate)."""
    F, R = int(rng.integers(2, 7)), int(rng.integers(1, 4))
    G = rng.uniform(0.0, 1.0, (R, F)) * (rng.uniform(size=(R, F)) < 0.8)
    B, k = rng.uniform(0.5, 5.0, F), float(rng.choice([1.0, 2.0]))
    step, budget, wc = float(rng.choice([0.5, 1.0, 2.0])), rng.uniform(2, 8, R), rng.random() < 0.5
    lower, upper = np.full(F, step), np.full(F, 30.0)
    T = cp.Variable(F, pos=True)
    lhs = G @ T if wc else cp.norm(G @ cp.diag(T), 2, axis=1)
    cost = sum(B[i] * cp.power(T[i], -k) for i in range(F))
    problem = cp.Problem(cp.Minimize(cost), [lhs <= budget, T >= lower, T <= upper])
    problem.solve(cp.CLARABEL)
    if problem.status != cp.OPTIMAL:
        return None
    Tc = np.clip(T.value, lower, upper)

    def excess(x):
        stack = G @ x if wc else np.sqrt(np.sum((G * x) ** 2, axis=1))
        return float(np.sum(np.maximum(stack - budget * (1 + 1e-7), 0.0)))

    settings = AllocationSettings(step_linear=step)
    grids = [Grid("linear", settings, lo, hi) for lo, hi in zip(lower, upper, strict=True)]
    costs = [lambda t, b=b: b * t**-k for b in B]
    return Tc, grids, costs, excess, settings, lower


def _enumerated(Tc, grids, costs, excess):
    """The cheapest rounding with every band one step down or up that meets the budget."""
    best = None
    for combo in itertools.product(
        *[(g.floor(t), g.ceil(t)) for g, t in zip(grids, Tc, strict=True)]
    ):
        x = np.array([v for v in combo if v is not None])
        if len(x) == len(Tc) and excess(x) == 0:
            c = sum(f(v) for f, v in zip(costs, x, strict=True))
            best = c if best is None or c < best else best
    return best


def test_the_greedy_against_every_rounding_on_random_problems():
    rng = np.random.default_rng(1)
    ratios, below_down = [], 0
    with np.errstate(all="ignore"):
        import warnings

        warnings.filterwarnings("ignore", "Solution may be inaccurate")
        problems = [_random_problem(rng) for _ in range(80)]
    for Tc, grids, costs, excess, settings, lower in filter(None, problems):
        if excess(Tc) > 0:  # the solver's optimum must meet the budget to be rounded
            continue
        got = repair(Tc, grids, costs, excess)
        assert excess(got) == 0 and all(g.holds(v) for g, v in zip(grids, got, strict=True))
        cost = sum(f(v) for f, v in zip(costs, got, strict=True))
        down = round_down(Tc, ["linear"] * len(Tc), settings, lower)
        assert excess(down) == 0
        cost_down = sum(f(v) for f, v in zip(costs, down, strict=True))
        assert cost <= cost_down * (1 + 1e-12)
        below_down += cost < cost_down * (1 - 1e-3)
        ratios.append(cost / _enumerated(Tc, grids, costs, excess))
    assert len(ratios) > 60
    assert max(ratios) <= FACTOR
    assert np.mean(np.isclose(ratios, 1.0, rtol=1e-12) | (np.array(ratios) < 1)) > 0.9
    assert below_down > len(ratios) / 2  # round-down is dearer in most cases


def test_rounding_to_nearest_with_room_left_rounds_up():
    """Bands under a step with the budget (sum T <= 7) to spare: the nearest rounding
    (up) holds, where round-down (1, 2, 1) would nearly double the cost."""
    grids = [Grid("linear", AllocationSettings(), 1.0, 10.0) for _ in range(3)]
    costs = [lambda t: 1.0 / t] * 3

    def excess(x):
        return max(float(x.sum()) - 7.0, 0.0)

    T = np.array([1.9, 2.9, 1.9])
    got = repair(T, grids, costs, excess)
    np.testing.assert_array_equal(got, [2.0, 3.0, 2.0])
    np.testing.assert_array_equal(round_down(T, ["linear"] * 3, AllocationSettings()), [1, 2, 1])


def test_the_repair_tightens_the_cheapest_band_per_px():
    """Two bands rounded up over a budget of 10 on sum a_i T_i (a = 1, 1): tightening
    the first (cost 1/T) from 3 to 2 costs 1/6 for 1 px, the second (cost 4/T) from 8
    to 7 costs 1/14 for 1 px: the second goes."""
    grids = [Grid("linear", AllocationSettings(), 1.0, 20.0) for _ in range(2)]
    costs = [lambda t: 1.0 / t, lambda t: 4.0 / t]

    def excess(x):
        return max(float(x.sum()) - 10.0, 0.0)

    got = repair(np.array([2.6, 7.4]), grids, costs, excess)  # nearest: 3, 7 meets it
    np.testing.assert_array_equal(got, [3.0, 7.0])
    got = repair(np.array([2.6, 7.6]), grids, costs, excess)  # nearest: 3, 8 = 11 > 10
    np.testing.assert_array_equal(got, [3.0, 7.0])
    costs = [lambda t: 4.0 / t, lambda t: 1.0 / t]  # now the first is dear: 4/6 against 1/56
    np.testing.assert_array_equal(repair(np.array([2.6, 7.6]), grids, costs, excess), [3.0, 7.0])
    costs = [lambda t: 1.0 / t, lambda t: 100.0 / t]  # 1/6 against 100/56: the first goes
    np.testing.assert_array_equal(repair(np.array([2.6, 7.6]), grids, costs, excess), [2.0, 8.0])


def test_fixed_bands_go_to_the_top_and_lengths_are_checked():
    grids = [Grid("linear", AllocationSettings(), 1.0, 8.5) for _ in range(2)]
    costs = [lambda t: 1.0 / t] * 2
    got = repair(np.array([2.2, 2.2]), grids, costs, lambda x: 0.0, fixed=[False, True])
    np.testing.assert_array_equal(got, [8.0, 8.0])  # the loosening pass and the cap
    got = repair(np.array([2.2, 2.2]), grids, costs, lambda x: max(x[0] - 2.0, 0.0), [0, 1])
    np.testing.assert_array_equal(got, [2.0, 8.0])
    with pytest.raises(ValueError, match="differ in length"):
        repair(np.array([1.0]), grids, costs, lambda x: 0.0)
    with pytest.raises(ValueError, match="must not grow"):
        repair(np.array([2.0, 2.0]), grids, costs, lambda x: 1.0)


@pytest.mark.parametrize("method", ["rss", "wc"])
@pytest.mark.parametrize("budget", [0.35, 0.8, 1.7])
def test_the_allocation_s_rounding_against_every_rounding(with_tolerances, method, budget):
    """The one-point study of five sources on a coarse step (bands of a few units):
    the allocation's rounding meets the surrogate, costs no more than round-down and
    at most FACTOR times the cheapest of the 32 roundings."""
    study = linear_study(with_tolerances, "reciprocal", 1.0)
    stack = Stackup.of(study, method, 3.0)
    Tc = Surrogate(stack).solve((budget, budget))
    grids, costs, excess = (
        _grids(study, stack),
        _costs(study, stack),
        _excess(stack, 1.0, (budget,) * 2),
    )
    got = repair(Tc, grids, costs, excess)
    assert np.all(stack.slack(got, (budget, budget)) <= 1e-7 * budget)
    assert all(g.holds(v) for g, v in zip(grids, got, strict=True))
    cost = sum(f(v) for f, v in zip(costs, got, strict=True))
    kinds = [study.kinds[study.sources.index(n)] for n in stack.free]
    down = round_down(Tc, kinds, study.allocation, stack.lower)
    assert cost <= sum(f(v) for f, v in zip(costs, down, strict=True)) * (1 + 1e-12)
    assert cost <= FACTOR * _enumerated(Tc, grids, costs, excess)
    assert set(stack.free) == set(B_COST)
