"""Tolerance allocation: the cheapest bands whose first-order stack meets the
pixel budget at every field point, verified by Monte Carlo on the exact model.

The surrogate problem, in drawing units, for every field point and direction r:

    rss:  coverage * || [a_ri c_i T_i]_free , [a_ri sigma_i]_locked ||_2 + |m_r| <= s * B_r
    wc:   sum_free |a_ri| T_i + sum_locked |a_ri| t_i + |m_r| <= s * B_r

with T the free half-widths, c_i = sigma_i / t_i from each source's distribution,
m_r the stack of mean shifts and fixed values, B the budget and s the surrogate
scale. The budget is a cvxpy Parameter, so a sweep or the bisection on s
re-solves without recompiling (DPP). Solved with Clarabel.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field, replace

import cvxpy as cp
import numpy as np
import pandas as pd

from tolalloc.analysis.montecarlo import simulate
from tolalloc.analysis.sampling import standard_deviation
from tolalloc.analysis.sensitivity import jacobian_px
from tolalloc.errors import InfeasibleBudget, TolallocError
from tolalloc.study.loader import SERIES, Budget

SOLVER = cp.CLARABEL
#: Clarabel's default duality gap (1e-8) leaves ~1e-5 relative in the bands;
#: allocations are compared with closed forms to 1e-4, so ask for more. Warm
#: starts from the previous budget's solution stall Clarabel on some budgets
#: ("inaccurate"); DPP's reuse of the compiled problem does not need them.
SOLVER_OPTIONS = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "warm_start": False}
BISECTION = {"max_halvings": 8, "rtol": 0.02, "max_steps": 8}


@dataclass
class Stackup:
    """The linearised stack of one study, rows = (field point, direction)."""

    study: object
    method: str
    coverage: float
    free: list[str]
    locked: list[str]
    G: np.ndarray  # (R, F): px per drawing unit of T, per row
    spread: np.ndarray  # (R,): locked sources' stack
    mean: np.ndarray  # (R,): |sum a mu|
    direction: np.ndarray  # (R,): 0 for x, 1 for y
    point: np.ndarray  # (R,): field point index
    lower: np.ndarray
    upper: np.ndarray
    current: np.ndarray

    @classmethod
    def of(cls, study, method, coverage):
        J = jacobian_px(study)  # (2, m, S)
        m = J.shape[1]
        A = J.reshape(2 * m, -1)  # rows: x at every point, then y
        names = [s for s in study.sources if s in study.tolerances and study.tolerances[s].random]
        free = [s for s in names if not study.tolerances[s].locked]
        locked = [s for s in names if study.tolerances[s].locked]
        col = {s: study.sources.index(s) for s in study.sources}
        mu = np.array(
            [study.tolerances[s].mean if s in study.tolerances else 0.0 for s in study.sources]
        )
        half = {s: study.tolerances[s].half_width for s in names}
        ratio = {s: standard_deviation(study.tolerances[s]) / half[s] for s in names}
        if method == "rss":
            G = (
                np.column_stack([coverage * A[:, col[s]] * ratio[s] for s in free])
                if free
                else None
            )
            L = [coverage * A[:, col[s]] * ratio[s] * half[s] for s in locked]
            spread = np.sqrt(np.sum(np.square(L), axis=0)) if L else np.zeros(2 * m)
        else:
            G = np.column_stack([np.abs(A[:, col[s]]) for s in free]) if free else None
            spread = np.sum([np.abs(A[:, col[s]]) * half[s] for s in locked], axis=0) + np.zeros(
                2 * m
            )
        lower, upper = _bounds(study, free)
        return cls(
            study,
            method,
            coverage,
            free,
            locked,
            np.zeros((2 * m, 0)) if G is None else G,
            spread,
            np.abs(A @ mu),
            np.repeat([0, 1], m),
            np.tile(np.arange(m), 2),
            lower,
            upper,
            np.array([half[s] for s in free]),
        )

    def slack(self, T, budget_px):
        """How far each row's stack exceeds its budget (px; <= 0 where it fits)."""
        return self.stack(T) - np.asarray(budget_px)[self.direction]

    def stack(self, T):
        """The stack of every row (px) for free half-widths ``T``."""
        if self.method == "rss":
            return np.sqrt(np.sum((self.G * T) ** 2, axis=1) + self.spread**2) + self.mean
        return self.G @ T + self.spread + self.mean


def _bounds(study, free):
    s = study.allocation
    lower, upper = [], []
    for name in free:
        tol = study.tolerances[name]
        step = s.step_linear if name.startswith("delta") else s.step_angular
        lo = tol.min_band if tol.min_band is not None else step
        lo = max(lo, abs(tol.shift) * (1 + 1e-9))  # keep a shifted mean inside its band
        hi = tol.max_band if tol.max_band is not None else s.loosest_factor * tol.half_width
        if hi <= lo:
            raise TolallocError(
                f"max ({hi:g}) must exceed min ({lo:g})", str(study.path), f"[tolerances] {name}"
            )
        lower.append(lo)
        upper.append(hi)
    return np.array(lower), np.array(upper)


class Surrogate:
    """The convex surrogate problem, compiled once, re-solved per budget.

    The variables are the bands relative to their current values (``T = T0 x``),
    so that every variable, and every cone's auxiliary variable, is near 1:
    in raw drawing units Clarabel stalls ("inaccurate") on some budgets.
    """

    def __init__(self, stackup: Stackup):
        self.s = s = stackup
        study, T0 = s.study, s.current
        self.budget = cp.Parameter(2, nonneg=True, name="budget_px")
        self.x = cp.Variable(len(s.free), name="band_over_current")
        E = np.eye(2)[s.direction]  # (R, 2): picks each row's budget
        rhs = E @ self.budget - s.mean
        G = s.G * T0
        if s.method == "rss":
            lhs = cp.norm(cp.hstack([G @ cp.diag(self.x), s.spread[:, None]]), 2, axis=1)
        else:
            lhs = G @ self.x + s.spread
        self.constraints = [lhs <= rhs, self.x >= s.lower / T0, self.x <= s.upper / T0]
        cost = sum(study.cost_of(n).expression(self.x[i], T0[i]) for i, n in enumerate(s.free))
        self.problem = cp.Problem(cp.Minimize(cost), self.constraints)

    def solve(self, budget_px):
        """Optimal free half-widths for a budget ``(x_px, y_px)``; raises if infeasible."""
        budget_px = np.asarray(budget_px, dtype=float)
        if np.any(self.s.slack(self.s.lower, budget_px) > 0):
            raise InfeasibleBudget(explain_infeasible(self.s, budget_px))
        self.budget.value = budget_px
        status = None
        for options in (SOLVER_OPTIONS, {"warm_start": False}):  # tight, then Clarabel's defaults
            try:
                with warnings.catch_warnings():  # an inaccurate status is handled below
                    warnings.filterwarnings("ignore", "Solution may be inaccurate")
                    self.problem.solve(solver=SOLVER, **options)
                status = self.problem.status
            except cp.SolverError:
                status = "solver error"
            if status == cp.OPTIMAL:
                return np.clip(self.x.value * self.s.current, self.s.lower, self.s.upper)
        raise TolallocError(f"the solver returned {status!r}; no allocation is reported")


def explain_infeasible(s: Stackup, budget_px, shown=3) -> str:
    """Which rows cannot be met, and what uses up their budget.

    This is the elastic-slack problem (minimise the total slack added to the
    budgets, bands within bounds) solved in closed form: every stack grows with
    every band, so the least slack is at the tightest bounds.
    """
    slack = s.slack(s.lower, budget_px)
    worst = [r for r in np.argsort(-slack)[:shown] if slack[r] > 0]
    P = s.study.field_mm
    lines = [
        f"no allocation within the bounds meets the budget ({budget_px[0]:g} px in x, "
        f"{budget_px[1]:g} px in y); binding:"
    ]
    for r in worst:
        d, p = "xy"[s.direction[r]], P[s.point[r]]
        need = budget_px[s.direction[r]] + slack[r]
        lines.append(
            f"  {d} at ({p[0]:g}, {p[1]:g}) mm needs {need:.3g} px; "
            + ", ".join(_users(s, r, s.lower))
        )
    return "\n".join(lines)


def _users(s: Stackup, r, T, shown=4):
    """The sources that use up row r: locked at their band, free at their bound."""
    study = s.study
    J = jacobian_px(study)[s.direction[r], s.point[r]]
    parts = []
    for name in s.locked + s.free:
        tol = study.tolerances[name]
        t = tol.half_width if name in s.locked else T[s.free.index(name)]
        a = abs(J[study.sources.index(name)]) * t
        if s.method == "rss":
            a *= s.coverage * standard_deviation(tol) / tol.half_width
        how = (
            "locked"
            if name in s.locked
            else ("at its min" if np.isclose(t, s.lower[s.free.index(name)]) else "free")
        )
        parts.append((a, f"{name} ({how}, {t:g} {study.drawing_units(name)}) {a:.3g} px"))
    parts.sort(key=lambda x: -x[0])
    out = [p for _, p in parts[:shown]]
    if s.mean[r] > 0:
        out.append(f"mean shifts and fixed values {s.mean[r]:.3g} px")
    return out


def round_down(T, names, settings):
    """Round half-widths down to the drawing step (or preferred-number series)."""
    out = []
    for t, name in zip(T, names, strict=True):
        if settings.series is not None:
            decade = 10.0 ** math.floor(math.log10(t) + 1e-12)
            steps = [
                v * decade
                for v in SERIES[settings.series] + (10.0,)
                if v * decade <= t * (1 + 1e-12)
            ]
            out.append(max(steps))
        else:
            step = settings.step_linear if name.startswith("delta") else settings.step_angular
            # The solver's optimum may sit a hair under a step: do not lose the step.
            out.append(math.floor(t / step * (1 + 1e-6)) * step)
    return np.array(out)


@dataclass
class Attempt:
    scale: float
    budget_px: tuple
    cost: float
    yield_: float
    yield_ci: tuple
    passed: bool
    rounded: bool = False
    current: bool = False


@dataclass
class AllocationResult:
    """An allocation and its verification.

    Attributes
    ----------
    status : str
        ``"verified"`` (the rounded bands' yield interval clears the target) or
        ``"unverified"``.
    kept_current : bool
        The current bands already verify and cost less than the proposal, so
        they are the answer.
    tolerances : dict
        Source to proposed half-width (drawing units), locked sources included.
    continuous : dict
        The surrogate optimum before rounding.
    study : Study
        The study with the proposed bands and the requested budget.
    """

    status: str
    method: str
    budget_px: tuple
    yield_target: float
    tolerances: dict
    continuous: dict
    cost: float
    cost_before: float
    surrogate_scale: float
    kept_current: bool = False
    attempts: list = field(default_factory=list)
    verification: object = None
    study: object = None
    parent: object = None
    samples: int = 0
    seed: int = 0
    solve_s: float = 0.0

    @property
    def verified_yield(self):
        return self.verification.yield_

    @property
    def yield_ci(self):
        return self.verification.yield_ci

    def to_pandas(self) -> pd.DataFrame:
        """Current against proposed band per source, with costs."""
        rows = []
        for name, t in self.tolerances.items():
            old = self.parent.tolerances[name].half_width
            cost = self.parent.cost_of(name)
            rows.append(
                {
                    "name": name,
                    "unit": self.parent.drawing_units(name),
                    "current_band": old,
                    "proposed_band": t,
                    "change": "tighter"
                    if t < old - 1e-12
                    else ("looser" if t > old + 1e-12 else "same"),
                    "locked": self.parent.tolerances[name].locked,
                    "cost_current": float(cost.value(old)),
                    "cost_proposed": float(cost.value(t)),
                }
            )
        return pd.DataFrame(rows)

    def to_dict(self) -> dict:
        return {
            "status": self.status,
            "method": self.method,
            "cost": self.cost,
            "cost_before": self.cost_before,
            "tolerances": dict(self.tolerances),
            "units": {n: self.parent.drawing_units(n) for n in self.tolerances},
            "verified_yield": self.verified_yield,
            "yield_ci": list(self.yield_ci),
            "yield_target": self.yield_target,
            "budget_px": {"x": self.budget_px[0], "y": self.budget_px[1]},
            "surrogate_budget_px": {
                "x": self.surrogate_scale * self.budget_px[0],
                "y": self.surrogate_scale * self.budget_px[1],
            },
            "surrogate_scale": self.surrogate_scale,
            "kept_current": self.kept_current,
            "iterations": len(self.attempts),
            "attempts": [a.__dict__ | {"yield": a.yield_} for a in self.attempts],
            "samples": self.samples,
            "seed": self.seed,
        }


def total_cost(study, bands: dict) -> float:
    return float(sum(study.cost_of(n).value(t) for n, t in bands.items()))


def _cost(study, free, T, locked) -> float:
    return total_cost(study, dict(zip(free, T, strict=True)) | locked)


def allocate(
    study,
    budget_x=None,
    budget_y=None,
    yield_target=None,
    method=None,
    samples=None,
    seed=0,
    show_progress=False,
    backend=None,
) -> AllocationResult:
    """Cheapest bands meeting the budget, verified by Monte Carlo (see the module).

    ``backend`` runs the verification Monte Carlo (default: this machine's cores).
    """
    settings = study.allocation
    method = method or settings.method
    budget = (budget_x or study.budget.x_px, budget_y or study.budget.y_px)
    target = yield_target if yield_target is not None else study.budget.yield_target
    samples = samples or settings.samples
    base = replace(study, budget=Budget(budget[0], budget[1], target))
    stack = Stackup.of(base, method, settings.coverage)
    if not stack.free:
        raise TolallocError(
            "every band is locked: nothing to allocate", str(study.path), "[tolerances]"
        )
    surrogate = Surrogate(stack)
    locked = {n: study.tolerances[n].half_width for n in stack.locked}
    attempts = []

    def attempt(scale, rounded=None, current=False):
        t0 = time.perf_counter()
        T = surrogate.solve((scale * budget[0], scale * budget[1])) if rounded is None else rounded
        attempt.solve_s += time.perf_counter() - t0
        bands = dict(zip(stack.free, T, strict=True)) | locked
        trial = base.with_bands(bands)
        sim = simulate(trial, samples, seed, show_progress, backend=backend)
        ok = sim.yield_ci[0] >= target
        attempts.append(
            Attempt(
                scale,
                (scale * budget[0], scale * budget[1]),
                total_cost(study, bands),
                sim.yield_,
                sim.yield_ci,
                ok,
                rounded is not None,
                current,
            )
        )
        return T, trial, sim, ok

    attempt.solve_s = 0.0
    scale, best = _bisect(attempt, budget, target)
    T, _, _, _ = best
    R = np.maximum(round_down(T, stack.free, settings), stack.lower)
    _, trial, sim, ok = attempt(scale, rounded=R)
    kept = False
    if _cost(study, stack.free, stack.current, locked) < _cost(study, stack.free, R, locked):
        # Going round the loop must never make the drawing dearer: the current
        # bands stand if they verify and cost less than the proposal.
        _, now_trial, now_sim, now_ok = attempt(1.0, rounded=stack.current, current=True)
        if now_ok:
            R, trial, sim, ok, kept = stack.current, now_trial, now_sim, True, True
    bands = dict(zip(stack.free, R, strict=True)) | locked
    return AllocationResult(
        status="verified" if ok else "unverified",
        method=method,
        budget_px=budget,
        yield_target=target,
        tolerances={n: float(bands[n]) for n in stack.free + stack.locked},
        continuous={n: float(t) for n, t in zip(stack.free, T, strict=True)} | locked,
        cost=total_cost(study, bands),
        cost_before=total_cost(study, {n: study.tolerances[n].half_width for n in bands}),
        surrogate_scale=scale,
        kept_current=kept,
        attempts=attempts,
        verification=sim,
        study=trial,
        parent=study,
        samples=samples,
        seed=seed,
        solve_s=attempt.solve_s,
    )


def _bisect(attempt, budget, target):
    """Largest surrogate scale in (0, 1] whose allocation passes verification.

    Each trial passes (Monte Carlo clears the target), fails, or is infeasible
    (no bands within the bounds meet the scaled stack). Passing scales are kept
    as the lower bracket, failing ones as the upper, infeasible ones as a floor.
    """
    floor, fail, best, last_infeasible = 0.0, None, None, None
    scale = 1.0
    for _ in range(BISECTION["max_halvings"] + BISECTION["max_steps"]):
        try:
            result = attempt(scale)
        except InfeasibleBudget as exc:
            floor, last_infeasible = scale, exc
        else:
            if result[3]:
                best = (scale, result)
            else:
                fail = scale
        lo = best[0] if best else floor
        hi = fail if fail is not None else 1.0
        if best and (best[0] == 1.0 or (hi - lo) / hi < BISECTION["rtol"]):
            return best
        if not best and fail is not None and (fail - floor) / fail < BISECTION["rtol"]:
            break
        scale = 0.5 * (lo + hi) if (best or floor > 0) else scale / 2
    if best:
        return best
    if fail is None:  # infeasible at the requested budget itself
        raise last_infeasible
    why = f"\n{last_infeasible}" if last_infeasible else ""
    raise InfeasibleBudget(
        f"no allocation within the bounds meets ({budget[0]:g}, {budget[1]:g}) px at "
        f"{100 * target:.2f} % yield: the Monte Carlo yield stays below target down to "
        f"{fail:g} of the first-order budget, and {floor:g} of it is infeasible.{why}"
    )


def sweep(study, low, high, n, method=None, reuse=True):
    """Surrogate cost against budget (the same budget in x and y), no verification.

    Returns
    -------
    DataFrame
        ``budget_px``, ``cost`` (None where infeasible), ``status``; its
        ``attrs["solve_s"]`` is the total solve time.
    """
    method = method or study.allocation.method
    stack = Stackup.of(study, method, study.allocation.coverage)
    rows, surrogate, t0 = [], None, time.perf_counter()
    for b in np.linspace(low, high, n):
        if surrogate is None or not reuse:
            surrogate = Surrogate(stack)
        try:
            T = surrogate.solve((b, b))
            cost, status = total_cost(study, dict(zip(stack.free, T, strict=True))), "optimal"
        except InfeasibleBudget:
            cost, status = None, "infeasible"
        rows.append({"budget_px": float(b), "cost": cost, "status": status})
    df = pd.DataFrame(rows)
    df.attrs["solve_s"] = time.perf_counter() - t0
    df.attrs["method"] = method
    return df
