"""Cost models against their formulas written out by hand, their cvxpy form against
their numpy form, and the cost tables a study file gives (defaults, fall-backs, errors)."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from tolalloc.errors import ParameterError, TolallocError
from tolalloc.study.costs import CostModel

T = np.array([0.5, 1.0, 7.3, 40.0])
HAND = {
    "reciprocal": lambda T: 2.0 * (0.3 + 5.0 / T),
    "spotts": lambda T: 2.0 * (0.3 + 5.0 / T**2),
    "sutherland": lambda T: 2.0 * (0.3 + 5.0 * T**-1.7),
    "exponential": lambda T: 2.0 * (0.3 + 5.0 * np.exp(-0.25 * T)),
}


@pytest.mark.parametrize("model", sorted(HAND))
def test_value_is_the_formula(model):
    cost = CostModel(model, A=0.3, B=5.0, k=1.7, m=0.25, weight=2.0)
    np.testing.assert_allclose(cost.value(T), HAND[model](T), rtol=1e-13)


@pytest.mark.parametrize("model", sorted(HAND))
@pytest.mark.parametrize("unit", [1.0, 6.0])
def test_expression_is_the_value_and_convex(model, unit):
    cost = CostModel(model, A=0.3, B=5.0, k=1.7, m=0.25, weight=2.0)
    x = cp.Variable(len(T), pos=True)
    expr = cost.expression(x, unit)
    assert expr.is_dcp() and expr.is_convex()
    x.value = T / unit
    np.testing.assert_allclose(expr.value, HAND[model](T), rtol=1e-12)


def test_defaults_and_exponents():
    assert CostModel().value(4.0) == pytest.approx(0.25)  # reciprocal, B = 1
    assert CostModel("exponential").value(10.0) == pytest.approx(np.exp(-1.0))  # m = 0.1
    assert CostModel("sutherland").value(4.0) == pytest.approx(0.25)  # k = 1
    assert CostModel(A=2.0).value(4.0) == pytest.approx(2.25)  # weight 1
    x = cp.Variable(pos=True)
    x.value = 4.0
    assert CostModel().expression(x).value == pytest.approx(0.25)  # unit 1 by default
    assert [CostModel(m, k=3.0).exponent for m in ("reciprocal", "spotts", "sutherland")] == [
        1.0,
        2.0,
        3.0,
    ]


def _study(with_tolerances, paper_costs, entry):
    return with_tolerances(f"delta12x = {entry}\neps15y = 10\n", replace=paper_costs)


PAPER_LINEAR = '[costs.linear]\nmodel = "reciprocal"\nA = 0.0\nB = 10.0'


def test_a_sources_cost_falls_back_to_its_kinds_table(with_tolerances):
    kind = [(PAPER_LINEAR, '[costs.linear]\nmodel = "spotts"\nA = 1.0\nB = 8.0')]
    study = _study(with_tolerances, kind, "{ band = 10, cost = { weight = 3 } }")
    cost = study.cost_of("delta12x")
    assert (cost.model, cost.A, cost.B, cost.weight) == ("spotts", 1.0, 8.0, 3.0)
    assert cost.value(2.0) == pytest.approx(3.0 * (1.0 + 8.0 / 4.0))
    assert study.cost_of("eps15y").value(10.0) == pytest.approx(1.0)  # [costs.angular]: 10 / T
    assert study.cost() == pytest.approx(3.0 * (1.0 + 8.0 / 100.0) + 1.0)
    assert study.cost({"delta12x": 2.0}) == pytest.approx(3.0 * 3.0 + 1.0)
    with pytest.raises(ParameterError, match="delta56x has no band"):
        study.cost({"delta56x": 2.0})  # no band in this study: nothing to price


@pytest.mark.parametrize(
    "cost, key",
    [
        ('{ model = "quadratic" }', "delta12x.cost"),
        ("{ B = 0 }", "delta12x.cost"),
        ("{ A = -1 }", "delta12x.cost"),
        ("{ k = 0 }", "delta12x.cost"),
        ("{ m = -0.1 }", "delta12x.cost"),
        ("{ weight = 0 }", "delta12x.cost"),
        ("{ C = 1 }", "delta12x.cost"),
        ("3.0", "delta12x.cost"),
    ],
)
def test_bad_cost_tables_name_their_key(with_tolerances, cost, key):
    with pytest.raises(TolallocError) as err:
        _study(with_tolerances, (), f"{{ band = 10, cost = {cost} }}")
    assert key in str(err.value)
