"""Rounding allocated half-widths to what a drawing states: a multiple of the
drawing step of the band's kind, or a value of a preferred-number series.

The surrogate's budget is a cone (RSS) or a polytope (WC) in the bands, so the
cheapest rounding is a mixed-integer cone problem the bundled solvers do not
solve. :func:`repair` is a greedy instead: each band goes to the nearest drawn
value within its bounds, then, while the surrogate's budget is exceeded, the
band whose next value down buys back the most budget per unit of cost is
tightened one value; then every band that can go one value up without breaking
the budget does, dearest saving first. The cheaper of that and the plain
round-down (always feasible: every stack grows with every band) is the answer.

Values carry the step's decimals, so that they are shown and written as drawn
(``12.03``, not ``12.030000000000001``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from tolalloc.study.steps import SERIES, decimals

#: A value within this fraction of a step (or of a series value) is on it: the
#: solver's optimum may sit a hair under a step.
_HAIR = 1e-6


class Grid:
    """The values one band may be drawn at: on its step or series, within ``[lower, upper]``.

    ``lower`` itself is a value too when it is off the step (a source's ``min``, or the
    bound that keeps a shifted mean inside its band), so that there is always one.

    Parameters
    ----------
    kind : {"linear", "angular"}
        The band's kind (its step).
    settings : AllocationSettings
        The study's steps and series.
    lower, upper : float
        The bounds, drawing units, ``0 < lower < upper``.
    """

    def __init__(self, kind: str, settings, lower: float, upper: float):
        self.settings, self.kind = settings, kind
        self.lower, self.upper = float(lower), float(upper)

    def floor(self, t: float) -> float | None:
        """The largest grid value <= ``t`` (to a hair) within the bounds, or None."""
        v = _down(t, self.kind, self.settings)
        if v >= self.lower * (1 - 1e-12):
            return v if v <= self.upper * (1 + 1e-12) else self.top()
        return self.lower if t >= self.lower * (1 - 1e-12) else None

    def ceil(self, t: float) -> float | None:
        """The smallest grid value >= ``t`` (to a hair) within the bounds, or None."""
        if t <= self.lower * (1 + 1e-12):
            return self.lower
        v = _up(t, self.kind, self.settings)
        return v if v <= self.upper * (1 + 1e-12) else None

    def nearest(self, t: float) -> float:
        """The grid value nearest ``t`` (by ratio on a series), ties to the tighter one."""
        t = min(max(float(t), self.lower), self.upper)
        lo, hi = self.floor(t), self.ceil(t)
        if hi is None:
            return lo
        if lo is None:
            return hi
        if self.settings.series is not None:
            return hi if math.log(hi / t) < math.log(t / lo) else lo
        return hi if hi - t < t - lo else lo

    def below(self, v: float) -> float | None:
        """The next grid value under ``v``, or None at the bottom."""
        if v <= self.lower * (1 + 1e-12):
            return None
        w = _next(v, self.kind, self.settings, -1)
        return w if w >= self.lower * (1 - 1e-12) else self.lower

    def above(self, v: float) -> float | None:
        """The next grid value over ``v``, or None at the top."""
        w = _next(max(v, self.lower), self.kind, self.settings, +1)
        return w if w <= self.upper * (1 + 1e-12) else None

    def top(self) -> float:
        """The loosest grid value (the band of a source the stack does not see)."""
        v = _down(self.upper, self.kind, self.settings)
        return v if v >= self.lower * (1 - 1e-12) else self.lower

    def holds(self, v: float) -> bool:
        """Whether ``v`` is a grid value (within the bounds, on the step or at ``lower``)."""
        v = float(v)
        if not self.lower * (1 - 1e-12) <= v <= self.upper * (1 + 1e-12):
            return False
        return math.isclose(v, self.lower, rel_tol=1e-12) or math.isclose(
            _down(v, self.kind, self.settings), v, rel_tol=1e-9
        )


def repair(
    T,
    grids: Sequence[Grid],
    costs: Sequence[Callable[[float], float]],
    excess: Callable[[np.ndarray], float],
    fixed=None,
) -> np.ndarray:
    """Round half-widths to their grids at least cost while ``excess`` stays 0 (greedy).

    Parameters
    ----------
    T : array_like, shape (F,)
        The continuous half-widths, drawing units, meeting the budget.
    grids : sequence of Grid, length F
    costs : sequence of callable, length F
        Each band's cost at a half-width.
    excess : callable
        ``excess(T) -> float``: how far half-widths ``T`` (shape (F,)) exceed the
        surrogate's budget, summed over rows (px, 0 where it holds); it must not grow
        when a band is tightened.
    fixed : array_like of bool, shape (F,), optional
        Bands set to their grid's top whatever (sources the stack does not see).

    Returns
    -------
    ndarray, shape (F,)
        Grid values with ``excess == 0``, costing no more than the round-down.
    """
    T = np.asarray(T, dtype=float)
    if len(grids) != len(T) or len(costs) != len(T):
        raise ValueError("T, grids and costs differ in length")
    fixed = np.zeros(len(T), dtype=bool) if fixed is None else np.asarray(fixed, dtype=bool)
    near = np.array(
        [g.top() if f else g.nearest(t) for g, t, f in zip(grids, T, fixed, strict=True)]
    )
    down = np.array([g.top() if f else g.floor(t) for g, t, f in zip(grids, T, fixed, strict=True)])
    options = [
        _loosen(x, grids, costs, excess) for x in (_tighten(near, grids, costs, excess), down)
    ]
    options = [x for x in options if excess(x) <= 0]
    if not options:  # only if excess grows with a band: a broken caller
        raise ValueError("no rounding meets the budget: excess must not grow as bands tighten")
    return min(options, key=lambda x: _total(x, costs))


def _total(x, costs) -> float:
    return float(sum(c(v) for c, v in zip(costs, x, strict=True)))


def _tighten(x, grids, costs, excess) -> np.ndarray:
    """Tighten one band a value at a time, least cost per px of excess recovered, until 0."""
    x = x.copy()
    over = excess(x)
    while over > 0:
        best = None
        for i, g in enumerate(grids):
            v = g.below(x[i])
            if v is None:
                continue
            y = x.copy()
            y[i] = v
            gain = over - excess(y)
            if gain <= 0:
                continue
            ratio = (costs[i](v) - costs[i](x[i])) / gain
            if best is None or ratio < best[0]:
                best = (ratio, i, v)
        if best is None:
            return x  # nothing helps: left to the round-down
        x[best[1]] = best[2]
        over = excess(x)
    return x


def _loosen(x, grids, costs, excess) -> np.ndarray:
    """Loosen one band a value at a time, largest saving first, while the budget holds."""
    x = x.copy()
    if excess(x) > 0:
        return x
    while True:
        best = None
        for i, g in enumerate(grids):
            v = g.above(x[i])
            if v is None:
                continue
            saving = costs[i](x[i]) - costs[i](v)
            if saving <= 0 or (best is not None and saving <= best[0]):
                continue
            y = x.copy()
            y[i] = v
            if excess(y) <= 0:
                best = (saving, i, v)
        if best is None:
            return x
        x[best[1]] = best[2]


def round_down(T, kinds, settings, lower=None) -> np.ndarray:
    """Round half-widths down to the drawing step (or the preferred-number series).

    Parameters
    ----------
    T : array_like, shape (F,)
        Half-widths, drawing units, positive.
    kinds : sequence of str, length F
        ``"linear"`` or ``"angular"`` for each half-width (its step).
    settings : AllocationSettings
        The study's steps and series.
    lower : array_like, shape (F,), optional
        Bounds the result may not go below: where rounding down would, the
        bound itself is returned (tighter than ``T``, so the budget still holds).

    Returns
    -------
    ndarray, shape (F,)
    """
    out = np.array(
        [_down(float(t), kind, settings) for t, kind in zip(np.asarray(T), kinds, strict=True)]
    )
    return out if lower is None else np.maximum(out, lower)


def _series_values(t: float, series: str) -> list[float]:
    """The series' values of the decades about ``t``, ascending, each with its decimals."""
    exponent = math.floor(math.log10(t))
    return [
        round(v * 10.0**e, decimals(v) - e)
        for e in (exponent - 1, exponent, exponent + 1)
        for v in SERIES[series]
    ]


def _down(t: float, kind: str, settings) -> float:
    if settings.series is not None:
        # The next decade's first value closes this one: a t a hair under 100 rounds to 100.
        return max(c for c in _series_values(t, settings.series) if c <= t * (1 + 1e-12))
    step = settings.step(kind)
    # The solver's optimum may sit a hair under a step: do not lose the step.
    return round(math.floor(t / step * (1 + _HAIR)) * step, decimals(step))


def _next(v: float, kind: str, settings, way: int) -> float:
    """The step's (or series') value next to ``v``: below (``way`` -1) or above (+1)."""
    if settings.series is not None:
        values = _series_values(v, settings.series)
        if way < 0:
            return max(c for c in values if c < v * (1 - 1e-9))
        return min(c for c in values if c > v * (1 + 1e-9))
    half = 0.5 * settings.step(kind)
    return _down(v - half, kind, settings) if way < 0 else _up(v + half, kind, settings)


def _up(t: float, kind: str, settings) -> float:
    if settings.series is not None:
        return min(c for c in _series_values(t, settings.series) if c >= t * (1 - 1e-12))
    step = settings.step(kind)
    return round(math.ceil(t / step * (1 - _HAIR)) * step, decimals(step))
