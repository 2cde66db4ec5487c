"""Tolerance allocation: the cheapest bands whose first-order stack meets the
pixel budget at every field point, verified by Monte Carlo on the exact model.

The steps, each in its own module: the surrogate problem
(:mod:`~tolalloc.analysis.surrogate`), a bisection on the surrogate's budget
until the Monte Carlo yield clears the target (:mod:`~tolalloc.analysis.verification`),
rounding to the drawing steps at least cost (:mod:`~tolalloc.analysis.rounding`),
and the cost curve (:mod:`~tolalloc.analysis.cost_curve`). This module runs them in
order, and keeps the current bands where a re-allocation would change nothing worth
having, so that going round the drawing loop settles.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from tolalloc import arguments
from tolalloc.analysis.cost_curve import sweep
from tolalloc.analysis.montecarlo import Progress
from tolalloc.analysis.rounding import Grid, repair, round_down
from tolalloc.analysis.sequential import UNDECIDED
from tolalloc.analysis.stacks import check_surrogate_size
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
#: An undecided trial this close above the last passing scale (relative) ends the bisection.
UNDECIDED_GAP = 2 * BISECTION["rtol"]
#: The rounded bands may exceed the surrogate budget by this fraction of it (the
#: solver's optimum itself sits on it only to its tolerance).
SURROGATE_RTOL = 1e-7
#: A proposal must be cheaper than the current bands by more than this fraction to replace them.
COST_RTOL = 1e-9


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
        The current bands lie within their ``min``/``max`` bounds, on the drawing
        steps, and verify, and the rounded proposal is not cheaper: they are the answer
        (``tolerances`` equals the current bands).
    tolerances : dict
        Source to proposed half-width (drawing units), locked sources included.
    continuous : dict
        The surrogate optimum before rounding (free sources).
    rounded : dict
        The surrogate optimum rounded to the drawing steps, locked sources included
        (``tolerances`` unless the current bands were kept).
    cost, cost_before : float
        Cost of the proposed and of the current bands, locked ones included
        (:meth:`Study.cost`, as the sweep's curve).
    cost_continuous, cost_rounded : float
        Cost of the surrogate optimum before rounding (the sweep's value at the
        surrogate budget) and after it (``rounded``).
    capped : tuple of str
        Free sources the stack does not see (zero sensitivity everywhere, after
        calibration where calibrated): set to their cap, the loosest band their
        bounds allow.
    bounds : dict
        Free source to its ``(lower, upper)`` bounds, drawing units.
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
        The least maximum of machines a verification run may reach (its plan may
        allow more, and a sequential run stops once sure), and their seed.
    verified_seed : int or None
        The seed the final verification ran on (derived from ``seed``): ``simulate`` of
        the revision with it and :attr:`verified_samples` machines gives
        ``verified_yield`` again (the sequential method; importance sampling pools
        several runs).
    verdict_ci : (float, float)
        The yield interval the final verdict was read from: the sequential test's
        anytime-valid one, or importance sampling's (``yield_ci`` is the plain 95 %
        interval of the machines the final run drew, :attr:`verified_samples`).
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
    rounded: dict = field(default_factory=dict)
    cost_continuous: float = float("nan")
    cost_rounded: float = float("nan")
    capped: tuple = ()
    bounds: dict = field(default_factory=dict)
    attempts: list = field(default_factory=list)
    verification: object = None
    study: object = None
    parent: object = None
    samples: int = 0
    seed: int = 0
    solve_s: float = 0.0
    verdict_ci: tuple = ()
    verified_seed: int | None = None

    @property
    def verified_yield(self):
        return self.verification.yield_

    @property
    def verified_samples(self) -> int:
        """Machines the final verification ran (its sequential test may stop early)."""
        return int(self.verification.samples)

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
                    "capped": name in self.capped,
                    "continuous_band": self.continuous.get(name, old),
                    "cost_current": float(cost.value(old)),
                    "cost_proposed": float(cost.value(t)),
                }
            )
        return pd.DataFrame(rows)

    def to_dict(self) -> dict:
        """The allocation as ``allocate --json`` prints it (JSON types only)."""
        return {
            "status": self.status,
            "method": self.method,
            "cost": self.cost,
            "cost_before": self.cost_before,
            "cost_continuous": self.cost_continuous,
            "cost_rounded": self.cost_rounded,
            "tolerances": dict(self.tolerances),
            "continuous": dict(self.continuous),
            "rounded": dict(self.rounded),
            "capped": list(self.capped),
            "bounds": {n: list(b) for n, b in self.bounds.items()},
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
            "verified_samples": self.verified_samples,
            "verdict_ci": list(self.verdict_ci),
            "verified_seed": self.verified_seed,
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
    clears the target; the bands are rounded to the drawing step within their
    bounds at least cost while the surrogate still holds
    (:func:`~tolalloc.analysis.rounding.repair`; a source the stack does not see
    goes to its cap) and verified again. The current bands are the answer, unchanged,
    when they lie within their bounds and on the drawing step, verify, and the
    rounded proposal is not cheaper: allocating an allocation's result again at the
    same budget and yield changes nothing.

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
        Every band is locked, a source's bounds are empty, or the field is too large
        for the surrogate (:func:`~tolalloc.analysis.stacks.check_surrogate_size`).
    InfeasibleBudget
        No bands within the bounds meet the budget at the target yield.
    """
    budget, target, method, samples = _options(
        study, budget_x, budget_y, yield_target, method, samples
    )
    seed = arguments.seed("seed", seed)
    progress = arguments.callback("progress", progress)
    check_surrogate_size(study)  # before any work: a cone per point and direction
    settings = study.allocation
    base = replace(study, budget=Budget(budget[0], budget[1], target))
    stack = Stackup.of(base, method, settings.coverage)
    if not stack.free:
        raise StudyError(
            "every band is locked: nothing to allocate", str(study.path), "[tolerances]"
        )
    verifier = Verifier(base, Surrogate(stack), samples, seed, progress, backend)
    scale, best = _bisect(verifier.at_scale, budget, target)
    capped = stack.insensitive()
    continuous = np.where(capped, stack.upper, best.bands)
    grids = _grids(study, stack)
    rounded = repair(continuous, grids, _costs(study, stack), _excess(stack, scale, budget), capped)
    final, kept = None, False
    if _settled(study, stack, grids, verifier.bands(rounded)):
        now = verifier.given(stack.current, 1.0, current=True)
        if now.passed:
            final, kept = now, True
    if final is None:
        final = verifier.given(rounded, scale)
    bands = verifier.bands(final.bands)
    return AllocationResult(
        status="verified" if final.passed else "unverified",
        method=method,
        budget_px=budget,
        yield_target=target,
        tolerances={n: bands[n] for n in stack.free + stack.locked},
        continuous=dict(zip(stack.free, (float(t) for t in continuous), strict=True)),
        cost=study.cost(bands),
        cost_before=study.cost(),
        surrogate_scale=scale,
        kept_current=kept,
        rounded=verifier.bands(rounded),
        cost_continuous=study.cost(verifier.bands(continuous)),
        cost_rounded=study.cost(verifier.bands(rounded)),
        capped=tuple(n for n, c in zip(stack.free, capped, strict=True) if c),
        bounds={
            n: (float(lo), float(hi))
            for n, lo, hi in zip(stack.free, stack.lower, stack.upper, strict=True)
        },
        attempts=verifier.attempts,
        verification=final.simulation,
        study=final.study,
        parent=study,
        samples=samples,
        seed=seed,
        solve_s=verifier.solve_s,
        verdict_ci=tuple(float(v) for v in final.interval),
        verified_seed=None if final.seed is None else int(final.seed),
    )


def _grids(study, stack) -> list[Grid]:
    """The drawn values each free band may take: its step (or series) within its bounds."""
    kind = dict(zip(study.sources, study.kinds, strict=True))
    return [
        Grid(kind[n], study.allocation, lo, hi)
        for n, lo, hi in zip(stack.free, stack.lower, stack.upper, strict=True)
    ]


def _costs(study, stack) -> list:
    """Each free band's cost as a function of its half-width."""

    def priced(model):
        return lambda t: float(model.value(t))

    return [priced(study.cost_of(n)) for n in stack.free]


def _excess(stack, scale, budget):
    """How far free half-widths exceed the surrogate budget, px summed over rows (0: it holds)."""
    allowed = scale * np.asarray(budget, dtype=float)[stack.direction]

    def excess(T) -> float:
        over = stack.stack(T) - allowed * (1 + SURROGATE_RTOL)
        return float(np.sum(over[over > 0]))

    return excess


def _settled(study, stack, grids, proposal) -> bool:
    """Whether the current bands may stand against ``proposal`` (source to half-width):
    within their bounds, on their drawing steps, and the proposal no cheaper.

    The bounds and steps are a property of the part, not of the revision, so a
    revision an allocation wrote meets them, and allocating it again keeps it.
    """
    if not all(g.holds(t) for g, t in zip(grids, stack.current, strict=True)):  # and bounds
        return False
    now = study.cost()
    return study.cost(proposal) >= now - COST_RTOL * abs(now)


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
    A trial left undecided within :data:`UNDECIDED_GAP` of the last pass ends the search
    at that pass.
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
            if best and trial.decision == UNDECIDED and scale - best[0] < UNDECIDED_GAP * scale:
                # Its yield is the target's to within what the largest run resolves, and
                # so, this close, is a scale between it and the last pass: that run would
                # stop undecided too, at the most machines (a quarter of the paper study's).
                return best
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
