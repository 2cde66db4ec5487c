"""Cost models (study/costs.py) against closed forms written out here: A + B/T,
A + B/T^2, A + B T^-k and A + B exp(-m T) times the weight, at half-widths whose
costs are hand-computed; the cvxpy form at the optimum of a one-variable
problem whose minimiser is known in closed form; and every key's fall-back."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from tolalloc.analysis.cost_curve import sweep
from tolalloc.analysis.surrogate import Surrogate
from tolalloc.errors import ParameterError, TolallocError
from tolalloc.study.costs import DEFAULT, MODELS, CostModel


def test_closed_forms_at_hand_computed_points():
    # reciprocal A + B / T, weight 1: 0.5 + 8 / 4 = 2.5; 0.5 + 8 / 0.5 = 16.5
    np.testing.assert_array_equal(
        CostModel("reciprocal", A=0.5, B=8.0).value([4.0, 0.5]), [2.5, 16.5]
    )
    # spotts A + B / T^2 times weight 3: 3 (1 + 8 / 16) = 4.5; 3 (1 + 8 / 0.25) = 99
    spotts = CostModel("spotts", A=1.0, B=8.0, weight=3.0)
    np.testing.assert_allclose(spotts.value([4.0, 0.5]), [4.5, 99.0], rtol=1e-15)
    # sutherland k = 3: 2 + 16 / 8 = 4; exponential m = ln 2: 1 + 4 * 2^-3 = 1.5
    assert CostModel("sutherland", A=2.0, B=16.0, k=3.0).value(2.0) == pytest.approx(4.0, rel=1e-15)
    expo = CostModel("exponential", A=1.0, B=4.0, m=np.log(2.0))
    assert expo.value(3.0) == pytest.approx(1.5, rel=1e-14)
    # the exponent ignores k for the two named models
    assert CostModel("spotts", k=5.0).value(2.0) == pytest.approx(0.25, rel=1e-15)
    assert CostModel("reciprocal", k=5.0).value(2.0) == pytest.approx(0.5, rel=1e-15)
    assert CostModel("reciprocal").value(np.array([[2.0, 4.0]])).shape == (1, 2)


def test_defaults_are_the_documented_ones():
    assert DEFAULT == {"model": "reciprocal", "A": 0.0, "B": 1.0, "k": 1.0, "m": 0.1, "weight": 1.0}
    c = CostModel()
    assert (c.model, c.A, c.B, c.k, c.m, c.weight) == ("reciprocal", 0.0, 1.0, 1.0, 0.1, 1.0)
    assert MODELS == ("reciprocal", "spotts", "sutherland", "exponential")


@pytest.mark.parametrize(
    "model, B, closed",
    [
        # minimise w (A + B/T) + c T: T* = sqrt(w B / c)
        ("reciprocal", 8.0, lambda w, B, c: np.sqrt(w * B / c)),
        # minimise w (A + B/T^2) + c T: T* = (2 w B / c)^(1/3)
        ("spotts", 8.0, lambda w, B, c: np.cbrt(2 * w * B / c)),
    ],
)
@pytest.mark.parametrize("unit", [1.0, 5.0])
def test_cvxpy_form_has_the_closed_form_optimum(model, B, closed, unit):
    cost = CostModel(model, A=0.7, B=B, weight=2.0)
    x = cp.Variable(pos=True)
    c = 0.5
    problem = cp.Problem(cp.Minimize(cost.expression(x, unit) + c * unit * x))
    problem.solve()
    T = closed(2.0, B, c)
    assert unit * x.value == pytest.approx(T, rel=1e-4)
    expected = 2.0 * (0.7 + B * T**-cost.exponent) + c * T
    assert problem.value == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize(
    "key, value", [("A", 2.5), ("B", 3.0), ("k", 1.5), ("m", 0.2), ("weight", 4.0)]
)
def test_each_key_falls_back_to_the_kinds_table(with_tolerances, key, value):
    """[costs.linear] sets every key to a non-default; a source's own table that sets
    one key keeps the other five from its kind's table."""
    kind = 'model = "sutherland"\nA = 0.5\nB = 7.0\nk = 2.5\nm = 0.3\nweight = 1.5'
    replace = [('model = "reciprocal"\nA = 0.0\nB = 10.0', kind)]
    study = with_tolerances(
        f"delta12x = {{ band = 10, cost = {{ {key} = {value} }} }}\n", replace=replace
    )
    cost = study.cost_of("delta12x")
    base = {"model": "sutherland", "A": 0.5, "B": 7.0, "k": 2.5, "m": 0.3, "weight": 1.5}
    expected = base | {key: value}
    assert {k: getattr(cost, k) for k in base} == expected
    w, A, B, k = (expected[n] for n in ("weight", "A", "B", "k"))
    assert cost.value(2.0) == pytest.approx(w * (A + B * 2.0**-k), rel=1e-14)


def test_the_cost_curve_is_the_closed_form_of_one_free_band(at_points):
    """One point (0, 0), where delta12x moves the image by a = 1e-3 / 0.0304 px per um
    in x and delta12y by 1e-3 / 0.007 px per um in y. The RSS stack of delta12x at
    coverage 3 is a T (a normal band +-T is +-3 sigma), so budget b gives T = b / a and
    the curve is A + B a / b plus the locked band's own cost; below min = 30 um (a T =
    0.99 px) the budget cannot be met."""
    study = at_points(
        "delta12x = { band = 40, min = 30, max = 100, cost = { A = 0.5, B = 4.0 } }\n"
        'delta12y = { band = 2, lock = true, cost = { model = "spotts", A = 0.25, B = 12.0 } }\n'
    )
    a = 1e-3 / 0.0304
    locked = 0.25 + 12.0 / 2.0**2
    for method in (None, "rss", "wc"):
        df = sweep(study, 0.5, 2.0, 4, method=method)
        assert df.attrs["method"] == (method or "rss") and df.attrs["solve_s"] > 0
        assert list(df.budget_px) == [0.5, 1.0, 1.5, 2.0]
        assert list(df.status) == ["infeasible", "optimal", "optimal", "optimal"]
        assert df.cost[0] is None or np.isnan(df.cost[0])
        expected = [0.5 + 4.0 * a / b + locked for b in (1.0, 1.5, 2.0)]
        np.testing.assert_allclose(df.cost[1:].to_numpy(float), expected, rtol=1e-5)


def test_integer_half_widths_and_exponents_are_priced_as_floats():
    """Through the API T and k may be ints: 2 ** -2 is an error for numpy ints, a price
    for half-widths (16 / 4 = 4, 16 / 16 = 1)."""
    np.testing.assert_allclose(CostModel("sutherland", B=16.0, k=2).value(np.array([2, 4])), [4, 1])
    assert CostModel("spotts", B=16.0).value(4) == pytest.approx(1.0, rel=1e-15)


def test_a_cost_that_is_no_table_says_what_is_expected(with_tolerances):
    with pytest.raises(TolallocError) as err:
        with_tolerances("delta12x = { band = 10, cost = 3.0 }\n")
    message = str(err.value)
    assert "delta12x.cost" in message and "expected a table like" in message
    assert "got 3.0" in message


@pytest.mark.parametrize(
    "args, parameter, words",
    [
        ((-1.0, 2.0, 3), "low", "expected a positive number of px, got -1.0"),
        ((1.0, -2.0, 3), "high", "expected a positive number of px, got -2.0"),
        ((2.0, 1.5, 3), "high", "expected a budget above low (2 px), got 1.5"),
        ((0.5, 1.0, 1), "n", "expected at least 2 budgets, got 1"),
    ],
)
def test_the_cost_curves_refusals_name_parameter_and_unit(paper, args, parameter, words):
    with pytest.raises(ParameterError) as err:
        sweep(paper, *args)
    assert err.value.parameter == parameter and words in str(err.value)


@pytest.mark.parametrize("reuse, built", [(True, 1), (False, 3), (None, 1)])
def test_the_cost_curve_compiles_once_when_it_reuses(paper, monkeypatch, reuse, built):
    """``reuse`` (the default) re-solves one compiled problem; off, one per budget."""
    import tolalloc.analysis.cost_curve as cost_curve

    made = []

    def counting(stack):
        made.append(stack)
        return Surrogate(stack)

    monkeypatch.setattr(cost_curve, "Surrogate", counting)
    kwargs = {} if reuse is None else {"reuse": reuse}
    df = sweep(paper, 1.0, 2.0, 3, **kwargs)
    assert len(made) == built and (df.status == "optimal").all()
