"""The cost curve: the surrogate's least cost against the pixel budget."""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from tolalloc import arguments
from tolalloc.analysis.surrogate import Stackup, Surrogate
from tolalloc.errors import InfeasibleBudget, ParameterError
from tolalloc.study.loader import Study


def sweep(
    study: Study,
    low: float,
    high: float,
    n: int,
    method: str | None = None,
    reuse: bool = True,
) -> pd.DataFrame:
    """Surrogate cost against budget (the same budget in x and y), no verification.

    The cost is the study's one definition (:meth:`Study.cost`): every random
    band, the locked ones at their band included, as in an allocation's cost.

    Parameters
    ----------
    study : Study
        The study (its ``[allocation]`` table gives the method and coverage).
    low, high : float
        First and last budget, px, ``0 < low < high``.
    n : int
        Number of budgets, at least 2, evenly spaced.
    method : {"rss", "wc"}, optional
        The stack; default the study's ``[allocation] method``.
    reuse : bool
        Re-solve one compiled problem (True) or compile one per budget.

    Returns
    -------
    DataFrame
        ``budget_px``, ``cost`` (None where infeasible), ``status``; its
        ``attrs["solve_s"]`` is the total solve time and ``attrs["method"]`` the method.

    Raises
    ------
    ParameterError
        A budget that is not positive, ``high <= low``, ``n < 2``, an unknown method or
        a ``reuse`` that is not a bool.
    """
    arguments.study(study)
    low = arguments.positive_number("low", low, " of px")
    high = arguments.positive_number("high", high, " of px")
    if not low < high:
        raise ParameterError("high", f"expected a budget above low ({low:g} px), got {high:g}")
    if arguments.positive_int("n", n) < 2:
        raise ParameterError("n", f"expected at least 2 budgets, got {n!r}")
    reuse = arguments.flag("reuse", reuse)
    method = study.allocation.method if method is None else method  # Stackup.of checks it
    stack = Stackup.of(study, method, study.allocation.coverage)
    rows, surrogate, t0 = [], None, time.perf_counter()
    for b in np.linspace(low, high, n):
        if surrogate is None or not reuse:
            surrogate = Surrogate(stack)
        try:
            T = surrogate.solve((b, b))
            cost, status = study.cost(dict(zip(stack.free, T, strict=True))), "optimal"
        except InfeasibleBudget:
            cost, status = None, "infeasible"
        rows.append({"budget_px": float(b), "cost": cost, "status": status})
    df = pd.DataFrame(rows)
    df.attrs["solve_s"] = time.perf_counter() - t0
    df.attrs["method"] = method
    return df
