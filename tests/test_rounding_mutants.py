"""Edges of the rounding the broad tests leave open (found by mutation testing of
tolalloc/analysis/rounding.py): bounds met to a hair, bounds on the step, the kind's
own step, series ties and series values themselves, and the repair's checks.
Every expectation is worked by hand from the step/series and the bounds."""

from __future__ import annotations

import numpy as np
import pytest

from tolalloc.analysis.rounding import Grid, repair, round_down
from tolalloc.study.loader import AllocationSettings

STEP = AllocationSettings(step_linear=0.5, step_angular=2.0)
UNIT = AllocationSettings()  # step 1
HAIR_OVER_1 = 1.0 + 1e-13  # a lower bound a hair (1e-13) over the step value 1.0


def test_floor_caps_at_the_top_of_the_bounds():
    g = Grid("linear", STEP, 0.7, 4.2)  # values 0.7, 1.0, 1.5 .. 4.0
    assert g.floor(5.0) == 4.0 and g.floor(6.0) == 4.0  # 5.0, 6.0 are on the step, over 4.2


def test_bounds_met_to_a_hair_count_as_met():
    g = Grid("linear", STEP, 0.7, 4.2)
    assert g.floor(0.7 * (1 - 1e-12)) == 0.7  # a hair under lower: lower
    assert g.ceil(0.7 * (1 + 1e-12)) == 0.7  # a hair over lower: lower, not 1.0
    assert g.below(0.7 * (1 + 1e-12)) is None  # at the bottom
    assert g.holds(0.7 * (1 - 1e-12))
    assert not g.holds(0.7 * (1 + 1e-10))  # off the step, and not lower to 1e-12
    on = Grid("linear", STEP, 1.0, 4.0)  # upper on the step
    assert on.holds(4.0 * (1 + 1e-12))


def test_a_step_value_a_hair_under_lower_is_the_value():
    """lower = 1 + 1e-13: the step value 1.0 is within the 1e-12 hair, so it is
    returned as drawn (1.0), not replaced by the bound."""
    g = Grid("linear", STEP, HAIR_OVER_1, 4.2)
    assert repr(g.floor(1.2)) == "1.0"
    assert repr(g.below(1.5)) == "1.0"
    assert repr(Grid("linear", STEP, HAIR_OVER_1, 1.2).top()) == "1.0"


def test_an_upper_bound_on_the_step_is_a_value():
    g = Grid("linear", STEP, 1.0, 4.0)
    assert g.ceil(3.9) == 4.0 and g.ceil(4.0) == 4.0
    assert g.above(3.5) == 4.0 and g.above(4.0) is None
    assert g.floor(4.0) == 4.0 and g.top() == 4.0


def test_top_uses_the_band_s_kind_and_stays_in_the_bounds():
    # linear step 0.5: top of (0.7, 4.7) is 4.5 (the angular step 2 would give 4.0)
    assert Grid("linear", STEP, 0.7, 4.7).top() == 4.5
    assert Grid("angular", STEP, 2.0, 4.7).top() == 4.0
    # no step value in [0.7, 0.9] (0.5 is under): lower itself
    assert Grid("linear", STEP, 0.7, 0.9).top() == 0.7
    # (1.0, 1.7): 1.5 is the top, well over lower
    assert Grid("linear", STEP, 1.0, 1.7).top() == 1.5


def test_series_values_are_their_own_floor_ceil_and_a_tie_goes_down():
    r5 = Grid("linear", AllocationSettings(series="R5"), 0.05, 1000.0)
    # 2.0 is between 1.6 and 2.5 of R5 with 2.5 / 2.0 == 2.0 / 1.6 == 1.25: a tie
    assert r5.nearest(2.0) == 1.6
    r10 = Grid("linear", AllocationSettings(series="R10"), 0.05, 1000.0)
    assert r10.ceil(2.0) == 2.0 and r10.floor(2.0) == 2.0 and r10.ceil(3.15) == 3.15
    assert r10.ceil(2.01) == 2.5 and r10.below(2.0) == 1.6 and r10.above(2.0) == 2.5


def test_repair_checks_each_length_and_says_so():
    grids = [Grid("linear", UNIT, 1.0, 8.5) for _ in range(2)]
    costs = [lambda t: 1.0 / t] * 2
    T = np.array([2.2, 2.2])
    with pytest.raises(ValueError, match=r"^T, grids and costs differ in length$"):
        repair(T, grids, costs[:1], lambda x: 0.0)  # costs short
    with pytest.raises(ValueError, match=r"^T, grids and costs differ in length$"):
        repair(T, grids[:1], costs, lambda x: 0.0)  # grids short
    with pytest.raises(ValueError):
        repair(T, grids, costs, lambda x: 0.0, fixed=[False])  # fixed short
    with pytest.raises(
        ValueError,
        match=r"^no rounding meets the budget: excess must not grow as bands tighten$",
    ):
        repair(T, grids, costs, lambda x: 1.0)


def test_round_down_checks_the_kinds_length():
    with pytest.raises(ValueError):
        round_down([1.2, 2.7], ["linear"], UNIT)
    np.testing.assert_array_equal(round_down([1.2, 2.7], ["linear"] * 2, STEP), [1.0, 2.5])


def test_a_fixed_band_goes_to_its_top_even_when_dearer():
    """Band 1 costs t (looser is dearer) and the budget ignores it: left alone it
    would stay at 2 (nearest and floor of 2.2), fixed it goes to its top 8."""
    grids = [Grid("linear", UNIT, 1.0, 8.5) for _ in range(2)]
    costs = [lambda t: 1.0 / t, lambda t: t]

    def excess(x):
        return max(x[0] - 2.0, 0.0)

    got = repair(np.array([2.2, 2.2]), grids, costs, excess, fixed=[False, True])
    np.testing.assert_array_equal(got, [2.0, 8.0])
    got = repair(np.array([2.2, 2.2]), grids, costs, excess)
    np.testing.assert_array_equal(got, [2.0, 2.0])


def _linear(a, budget):
    a = np.asarray(a, dtype=float)
    return lambda x: max(float(a @ x) - budget, 0.0)


def _unit_grids(uppers):
    return [Grid("linear", UNIT, 1.0, u) for u in uppers]


def _reciprocal(B):
    return [lambda t, b=b: b / t for b in B]


def test_the_repair_weighs_cost_by_the_px_recovered():
    """a = (1, 2), budget 13.5, costs 4/t, 2/t, T = (5.9, 3.9): nearest (6, 4) is 14,
    0.5 over. Band 0 to 5: +4/5-4/6 = 0.133 for 0.5 px (0.267/px); band 1 to 3:
    +2/3-2/4 = 0.167 for 0.5 px (0.333/px): band 0 goes, (5, 4) = 13; neither can go
    up again (14, 15). Round-down (5, 3) = 11 loosens band 1 first (saving 0.167 over
    0.133) to (5, 4) too."""
    got = repair([5.9, 3.9], _unit_grids([20, 6]), _reciprocal([4, 2]), _linear([1, 2], 13.5))
    np.testing.assert_array_equal(got, [5.0, 4.0])


def test_a_tie_in_tightening_goes_to_the_first_band():
    """a = (2, 3), budget 19.5, costs 4/t, T = (3.8, 4.1): nearest (4, 4) is 20, 0.5
    over; either band to 3 costs 1/3 for 0.5 px: the first goes, (3, 4) = 18, and no
    band can go up (20, 21). Round-down is (3, 4) too."""
    got = repair([3.8, 4.1], _unit_grids([6, 20]), _reciprocal([4, 4]), _linear([2, 3], 19.5))
    np.testing.assert_array_equal(got, [3.0, 4.0])


def test_a_band_at_its_bottom_does_not_stop_the_tightening():
    """Sum <= 6, costs 4/t, 3/t, 4/t, T = (1.4, 3.7, 1.7): nearest (1, 4, 2) is 1 over;
    band 0 is at its bottom, band 1 to 3 costs 0.25, band 2 to 1 costs 2: (1, 3, 2),
    cost 7. Round-down (1, 3, 1) loosens band 0 (saving 2, first of two) to (2, 3, 1),
    cost 7 too: the tie keeps the tightened (1, 3, 2)."""
    got = repair(
        [1.4, 3.7, 1.7], _unit_grids([8, 20, 20]), _reciprocal([4, 3, 4]), _linear([1, 1, 1], 6)
    )
    np.testing.assert_array_equal(got, [1.0, 3.0, 2.0])


def test_the_repair_counts_only_the_excess_recovered():
    """a = (3, 1, 1), budget 21, costs 3/t, 4/t, 1/t, T = (4.6, 3.8, 4.3): nearest
    (5, 4, 4) is 23, 2 over. Band 0 to 4 recovers 2 px for 0.15 (0.075/px), band 1 to
    3 1 px for 0.333, band 2 to 3 1 px for 0.083: band 0, (4, 4, 4) = 20. Loosening:
    band 1 to 5 saves 0.2, band 2 to 5 0.05, band 0 to 5 breaks it: (4, 5, 4) = 21,
    then nothing. Round-down (4, 3, 4) loosens to (4, 4, 4) then (4, 5, 4) too."""
    got = repair(
        [4.6, 3.8, 4.3], _unit_grids([8, 6, 8]), _reciprocal([3, 4, 1]), _linear([3, 1, 1], 21)
    )
    np.testing.assert_array_equal(got, [4.0, 5.0, 4.0])


def test_the_loosening_takes_the_largest_saving():
    """a = (1, 3, 2), budget 19, costs 3/t, 2/t, 4/t, T = (3.9, 2.6, 4.0): nearest
    (4, 3, 4) is 21, 2 over. Band 0 to 3: 0.25 for 1 px; band 1 to 2: 0.333 for 2 px;
    band 2 to 3: 0.333 for 2 px (a tie: band 1). (4, 2, 4) = 18: band 0 to 5 (saving
    0.15) fits, 19; bands 1, 2 up do not. Round-down (3, 2, 4) = 17: band 0 to 4
    saves 0.25, band 2 to 5 0.2: band 0, then band 0 again: (5, 2, 4) as well."""
    got = repair(
        [3.9, 2.6, 4.0], _unit_grids([8, 6, 20]), _reciprocal([3, 2, 4]), _linear([1, 3, 2], 19)
    )
    np.testing.assert_array_equal(got, [5.0, 2.0, 4.0])


def test_a_tie_in_loosening_goes_to_the_first_band_and_no_saving_no_move():
    """Sum <= 5, costs 1/t, T = (2.2, 2.2): (2, 2) holds, either band up to 3 saves
    1/6: the first goes, (3, 2) = 5. A band whose cost does not change with its
    half-width is not loosened (nothing saved)."""
    got = repair([2.2, 2.2], _unit_grids([20, 20]), _reciprocal([1, 1]), _linear([1, 1], 5))
    np.testing.assert_array_equal(got, [3.0, 2.0])
    got = repair(
        [2.2, 2.2], _unit_grids([8.5, 8.5]), [lambda t: 1 / t, lambda t: 1.0], _linear([1, 0], 9)
    )
    np.testing.assert_array_equal(got, [8.0, 2.0])
