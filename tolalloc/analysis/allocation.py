"""Tolerance allocation: the cheapest bands whose first-order stack meets the
pixel budget at every field point, verified by Monte Carlo on the exact model.

The steps, each in its own module: the surrogate problem
(:mod:`~tolalloc.analysis.surrogate`), a bisection on the surrogate's budget
until the Monte Carlo yield clears the target (:mod:`~tolalloc.analysis.verification`),
rounding to the drawing steps (:mod:`~tolalloc.analysis.rounding`), and the
cost curve (:mod:`~tolalloc.analysis.cost_curve`). This module runs them in order.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import pandas as pd

from tolalloc import arguments
from tolalloc.analysis.cost_curve import sweep
from tolalloc.analysis.montecarlo import Progress
from tolalloc.analysis.rounding import round_down
from tolalloc.analysis.surrogate import METHODS, Stackup, Surrogate, explain_infeasible
from tolalloc.analysis.verification import Attempt, Trial, Verifier
from tolalloc.errors import InfeasibleBudget, StudyError
from tolalloc.study.loader import Budget, Study

if TYPE_CHECKING:
    from tolalloc.analysis.backends import DaskBackend, LocalBackend

__all__ = [
    "AllocationResult",
    "Attempt",
    "InfeasibleBudget",
    "Stackup",
    "Surrogate",
    "allocate",
    "explain_infeasible",
    "round_down",
    "sweep",
]

BISECTION = {"max_halvings": 8, "rtol": 0.02, "max_steps": 8}


@dataclass
class AllocationResult:
    """An allocation and its verification.

    Attributes
    ----------
    status : str
        ``"verified"`` (the rounded bands' yield interval clears the target) or
        ``"unverified"``.
    method : {"rss", "wc"}
        The surrogate's stack.
    budget_px : tuple of float
        The requested budget ``(x, y)``, px.
    yield_target : float
        The fraction of machines that must meet it.
    kept_current : bool
        The current bands lie within their ``min``/``max`` bounds, verify and
        cost less than the proposal, so they are the answer.
    tolerances : dict
        Source to proposed half-width (drawing units), locked sources included.
    continuous : dict
        The surrogate optimum before rounding.
    cost, cost_before : float
        Cost of the proposed and of the current bands, locked ones included
        (:meth:`Study.cost`, as the sweep's curve).
    surrogate_scale : float
        The surrogate budget over the requested one.
    attempts : list of Attempt
        Every verification run, in order.
    verification : SimulationResult
        The Monte Carlo run of the answer.
    study : Study
        The study with the proposed bands and the requested budget.
    parent : Study
        The study allocated.
    samples, seed : int
        Machines per verification run and their seed.
    solve_s : float
        Time spent in the solver, s.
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
    def cost_continuous(self) -> float:
        """Cost of the surrogate optimum before rounding (the sweep's value at the surrogate
        budget)."""
        return self.parent.cost(self.continuous)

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


def allocate(
    study: Study,
    budget_x: float | None = None,
    budget_y: float | None = None,
    yield_target: float | None = None,
    method: str | None = None,
    samples: int | None = None,
    seed: int = 0,
    progress: Progress | None = None,
    backend: LocalBackend | DaskBackend | None = None,
) -> AllocationResult:
    """Cheapest bands meeting the budget, verified by Monte Carlo.

    The surrogate's budget is bisected until its optimum's Monte Carlo yield
    clears the target; the bands are rounded down to the drawing step (never
    below a source's ``min``, never above its ``max``) and verified again. The
    current bands are kept when they lie within their bounds, verify and cost
    less than the proposal.

    Parameters
    ----------
    study : Study
        The study to allocate (its ``[allocation]`` table gives the defaults).
    budget_x, budget_y : float, optional
        Pixel budget in x and y (px, > 0); default the study's ``[budget]``.
    yield_target : float, optional
        Fraction of machines within the budget, in (0, 1); default the study's.
    method : {"rss", "wc"}, optional
        The surrogate's stack; default the study's ``[allocation] method``.
    samples : int, optional
        Machines per verification run (>= 1); default ``[allocation] samples``.
    seed : int
        Seed of every verification run (>= 0).
    progress : callable, optional
        Passed to every verification run's :func:`~tolalloc.analysis.montecarlo.simulate`:
        called as ``progress(done, planned)`` (machines) after each block.
    backend : LocalBackend or DaskBackend, optional
        Where the verification runs (default: this machine's cores).

    Returns
    -------
    AllocationResult

    Raises
    ------
    ParameterError
        An argument out of range, naming it.
    StudyError
        Every band is locked, or a source's bounds are empty.
    InfeasibleBudget
        No bands within the bounds meet the budget at the target yield.
    """
    budget, target, method, samples = _options(
        study, budget_x, budget_y, yield_target, method, samples
    )
    seed = arguments.seed("seed", seed)
    progress = arguments.callback("progress", progress)
    settings = study.allocation
    base = replace(study, budget=Budget(budget[0], budget[1], target))
    stack = Stackup.of(base, method, settings.coverage)
    if not stack.free:
        raise StudyError(
            "every band is locked: nothing to allocate", str(study.path), "[tolerances]"
        )
    verifier = Verifier(base, Surrogate(stack), samples, seed, progress, backend)
    scale, best = _bisect(verifier.at_scale, budget, target)
    kinds = [k for n, k in zip(study.sources, study.kinds, strict=True) if n in stack.free]
    final = verifier.given(round_down(best.bands, kinds, settings, stack.lower), scale)
    kept = False
    if stack.within_bounds(stack.current) and study.cost() < study.cost(
        verifier.bands(final.bands)
    ):
        # Going round the loop must never make the drawing dearer: the current
        # bands stand if they lie within their bounds, verify and cost less.
        now = verifier.given(stack.current, 1.0, current=True)
        if now.passed:
            final, kept = now, True
    bands = verifier.bands(final.bands)
    return AllocationResult(
        status="verified" if final.passed else "unverified",
        method=method,
        budget_px=budget,
        yield_target=target,
        tolerances={n: bands[n] for n in stack.free + stack.locked},
        continuous=verifier.bands(best.bands),
        cost=study.cost(bands),
        cost_before=study.cost(),
        surrogate_scale=scale,
        kept_current=kept,
        attempts=verifier.attempts,
        verification=final.simulation,
        study=final.study,
        parent=study,
        samples=samples,
        seed=seed,
        solve_s=verifier.solve_s,
    )


def _options(study, budget_x, budget_y, yield_target, method, samples):
    """The allocation's budget, yield target, method and samples, each checked.

    A given value is checked, never replaced: only None takes the study's setting.
    """
    arguments.study(study)
    settings = study.allocation
    given = {"budget_x": budget_x, "budget_y": budget_y, "yield_target": yield_target}
    given |= {"method": method, "samples": samples}
    default = {"budget_x": study.budget.x_px, "budget_y": study.budget.y_px}
    default |= {"yield_target": study.budget.yield_target}
    default |= {"method": settings.method, "samples": settings.samples}
    use = {k: default[k] if v is None else v for k, v in given.items()}
    budget = tuple(arguments.positive_number(k, use[k], " of px") for k in ("budget_x", "budget_y"))
    return (
        budget,
        arguments.fraction("yield_target", use["yield_target"]),
        arguments.choice("method", use["method"], METHODS),
        arguments.sample_count("samples", use["samples"]),
    )


def _bisect(try_scale, budget, target) -> tuple[float, Trial]:
    """Largest surrogate scale in (0, 1] whose allocation passes verification.

    Each trial passes (Monte Carlo clears the target), fails, or is infeasible
    (no bands within the bounds meet the scaled stack). Passing scales are kept
    as the lower bracket, failing ones as the upper, infeasible ones as a floor.
    """
    floor, fail, best, last_infeasible = 0.0, None, None, None
    scale = 1.0
    for _ in range(BISECTION["max_halvings"] + BISECTION["max_steps"]):
        try:
            trial = try_scale(scale)
        except InfeasibleBudget as exc:
            if scale == 1.0:  # infeasible at the requested budget: every smaller one is too
                raise
            floor, last_infeasible = scale, exc
        else:
            if trial.passed:
                best = (scale, trial)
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
    why = f"\n{last_infeasible}" if last_infeasible else ""
    raise InfeasibleBudget(
        f"no allocation within the bounds meets ({budget[0]:g}, {budget[1]:g}) px at "
        f"{100 * target:.2f} % yield: the Monte Carlo yield stays below target down to "
        f"{fail:g} of the first-order budget, and {floor:g} of it is infeasible.{why}"
    )
