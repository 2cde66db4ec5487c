"""Cost-tolerance models: what a band of half-width T (drawing units) costs.

- ``reciprocal``:  A + B / T
- ``spotts``:      A + B / T**2
- ``sutherland``:  A + B * T**-k
- ``exponential``: A + B * exp(-m T)

each times a ``weight``. All are convex and decreasing for T > 0, so a sum of
them is a valid objective for cvxpy (DCP).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tolalloc.study.reader import Reader

MODELS = ("reciprocal", "spotts", "sutherland", "exponential")
DEFAULT = {"model": "reciprocal", "A": 0.0, "B": 1.0, "k": 1.0, "m": 0.1, "weight": 1.0}


@dataclass(frozen=True)
class CostModel:
    """What a band of half-width T costs, in the study's (relative) cost unit.

    Attributes
    ----------
    model : str
        One of :data:`MODELS`.
    A : float
        Fixed cost of the feature, >= 0.
    B : float
        Scale of the tolerance-dependent part, > 0.
    k : float
        Sutherland's exponent (``reciprocal`` is k = 1, ``spotts`` k = 2), > 0.
    m : float
        Exponential model's rate, per drawing unit, > 0.
    weight : float
        Multiplies the whole cost, > 0.
    """

    model: str = DEFAULT["model"]
    A: float = DEFAULT["A"]
    B: float = DEFAULT["B"]
    k: float = DEFAULT["k"]
    m: float = DEFAULT["m"]
    weight: float = DEFAULT["weight"]

    @property
    def exponent(self) -> float:
        return {"reciprocal": 1.0, "spotts": 2.0}.get(self.model, self.k)

    def value(self, T):
        """Cost of half-width(s) ``T`` (drawing units, > 0; any shape): an array of that shape."""
        T = np.asarray(T, dtype=float)
        if self.model == "exponential":
            return self.weight * (self.A + self.B * np.exp(-self.m * T))
        return self.weight * (self.A + self.B * T ** (-self.exponent))

    def expression(self, x, unit=1.0):
        """The cost of ``T = unit * x`` as a cvxpy expression of a positive variable ``x``.

        Writing it in ``x`` keeps the solver's auxiliary variables near 1 when
        ``unit`` is the band's current size.
        """
        import cvxpy as cp  # here, not at the top: loading a study must not pay for cvxpy

        if self.model == "exponential":
            return self.weight * (self.A + self.B * cp.exp(-self.m * unit * x))
        scale = self.B * unit ** (-self.exponent)
        if self.exponent == 1.0:
            return self.weight * (self.A + scale * cp.inv_pos(x))
        return self.weight * (self.A + scale * cp.power(x, -self.exponent))


def parse_cost(r: Reader, table, where: str, base: CostModel | None = None) -> CostModel:
    """A cost table; keys not given fall back to ``base`` (or the defaults)."""
    if not isinstance(table, dict):
        r.fail(where, f'expected a table like {{ model = "reciprocal", B = 1 }}, got {table!r}')
    r.keys(table, DEFAULT, where)
    base = base or CostModel()
    model = r.string(table, "model", where, base.model, MODELS)
    return CostModel(
        model=model,
        A=r.number(table, "A", where, base.A, "nonnegative"),
        B=r.number(table, "B", where, base.B, "positive"),
        k=r.number(table, "k", where, base.k, "positive"),
        m=r.number(table, "m", where, base.m, "positive"),
        weight=r.number(table, "weight", where, base.weight, "positive"),
    )
