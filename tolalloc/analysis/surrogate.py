"""The allocation's surrogate: the linearised stack of a study and the convex
problem of the cheapest bands whose stack meets the budget at every field point.

For every field point and direction (a row r), in drawing units:

    rss:  coverage * || [a_ri c_i T_i]_free , [a_ri sigma_i]_locked ||_2 + |m_r| <= s * B_r
    wc:   sum_free |a_ri| T_i + sum_locked |a_ri| t_i + |m_r| <= s * B_r

with a the first-order sensitivities (px per drawing unit), T the free
half-widths, c_i = sigma_i / t_i from each source's distribution, t_i and
sigma_i a locked source's half-width and standard deviation, m_r the stack of
mean shifts, fixed values and measured rail tables, B the budget and s the surrogate scale. Every
source's mean, half-width and spread comes from
:func:`tolalloc.analysis.moments.source_bands`, the rail tables' shift from
:func:`~tolalloc.analysis.moments.rail_table_shift_px`. The budget is a cvxpy
Parameter, so a sweep or the bisection on s re-solves without recompiling
(DPP). Solved with Clarabel over the rows that bind: a few to start with, and any
the solution exceeds added (:data:`START_ROWS`); every row is checked, so the
optimum is the full problem's.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from tolalloc import arguments
from tolalloc.analysis.moments import rail_table_shift_px, source_bands
from tolalloc.analysis.sensitivity import jacobian_px
from tolalloc.errors import InfeasibleBudget, NumericalError, StudyError

METHODS = ("rss", "wc")
SOLVER = cp.CLARABEL
#: Clarabel's default duality gap (1e-8) leaves ~1e-5 relative in the bands;
#: allocations are compared with closed forms to 1e-4, so ask for more. Warm
#: starts from the previous budget's solution stall Clarabel on some budgets
#: ("inaccurate"); DPP's reuse of the compiled problem does not need them.
SOLVER_OPTIONS = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "warm_start": False}
#: Tight, then Clarabel's defaults, then its defaults started from the last iterate:
#: on some budgets the first two end "inaccurate" and a warm restart finishes in a few
#: iterations.
SOLVER_ATTEMPTS = (SOLVER_OPTIONS, {"warm_start": False}, {"warm_start": True})
#: Rows (field point and direction) a surrogate starts with, per direction: the largest
#: stacks at the current bands, at the lower and at the upper bounds. Most rows of a
#: field never bind, and Clarabel's time grows with the rows: a solution that exceeds a
#: left-out row's budget adds that row and is solved again, so the optimum is the full
#: problem's (every row is checked), found over a few of them.
START_ROWS = 4
#: A left-out row is exceeded when its stack is over its budget by more than this
#: fraction of it (Clarabel's own feasibility tolerance is 1e-8).
VIOLATION = 1e-9


@dataclass
class Stackup:
    """The linearised stack of one study; rows are (field point, direction), R = 2 m.

    Attributes
    ----------
    study : Study
    method : {"rss", "wc"}
    coverage : float
        RSS only: the stack is ``coverage`` standard deviations.
    free, locked : list of str
        The random sources the allocation sets, and those it keeps (F and K of them).
    G : ndarray, shape (R, F)
        px per drawing unit of each free half-width, per row (signed for RSS,
        absolute for WC).
    locked_px : ndarray, shape (R, K)
        Each locked source's term in each row, px, non-negative.
    spread : ndarray, shape (R,)
        The locked sources' stack, px: the norm (RSS) or the sum (WC) of ``locked_px``.
    mean : ndarray, shape (R,)
        ``|sum_i a_ri mu_i + r_r|``, px: mean shifts and fixed values (``mu`` the
        actual means for RSS, the worst-case centres for WC, as in
        :func:`~tolalloc.analysis.stacks.stacks`) and ``r`` the measured rail
        tables' shift of the row's point.
    direction, point : ndarray of int, shape (R,)
        0 for x, 1 for y; the field point's index.
    lower, upper : ndarray, shape (F,)
        Bounds on the free half-widths, drawing units.
    current : ndarray, shape (F,)
        The free sources' current half-widths, drawing units.
    """

    study: object
    method: str
    coverage: float
    free: list[str]
    locked: list[str]
    G: np.ndarray
    locked_px: np.ndarray
    spread: np.ndarray
    mean: np.ndarray
    direction: np.ndarray
    point: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    current: np.ndarray

    @classmethod
    def of(cls, study, method: str, coverage: float) -> Stackup:
        """The stack of ``study`` by ``method`` (``"rss"`` or ``"wc"``) at ``coverage``.

        Raises
        ------
        ParameterError
            ``method`` is not ``"rss"`` or ``"wc"``, or ``coverage`` is not positive.
        StudyError
            A source's ``max`` does not exceed its effective ``min``.
        """
        method = arguments.choice("method", method, METHODS)
        coverage = arguments.positive_number("coverage", coverage, " of standard deviations")
        if study.calibration.model != "none":
            return cls._calibrated(study, method, coverage)
        J = jacobian_px(study)  # (2, m, S)
        m = J.shape[1]
        A = J.reshape(2 * m, -1)  # rows: x at every point, then y
        bands = source_bands(study)
        half, sigma = bands.half, bands.sigma
        # The mean term as the first-order stacks have it: the actual means (RSS) or
        # the worst-case range's centres (WC), plus the measured rail tables' shift.
        centre = bands.mean if method == "rss" else bands.centre
        mean = np.abs(A @ centre + rail_table_shift_px(study).reshape(-1))
        col = {s: i for i, s in enumerate(study.sources)}
        names = [s for s in study.sources if s in study.tolerances and study.tolerances[s].random]
        free = [s for s in names if not study.tolerances[s].locked]
        locked = [s for s in names if study.tolerances[s].locked]
        fi, li = [col[s] for s in free], [col[s] for s in locked]
        if method == "rss":
            G = coverage * A[:, fi] * (sigma[fi] / half[fi])
            locked_px = np.abs(coverage * A[:, li] * sigma[li])
            spread = np.sqrt(np.sum(locked_px**2, axis=1))
        else:
            G = np.abs(A[:, fi])
            locked_px = np.abs(A[:, li]) * half[li]
            spread = np.sum(locked_px, axis=1)
        return cls._assemble(
            study, method, coverage, free, locked, G, locked_px, spread, mean, half[fi]
        )

    @classmethod
    def _calibrated(cls, study, method: str, coverage: float) -> Stackup:
        """The stack of the residual after the study's calibration (profiles expanded).

        RSS: ``coverage * sqrt(sum (A_i c_i T_i)^2 + fixed_var) + |mean|`` with
        :func:`tolalloc.analysis.calibration.surrogate_terms`; ``fixed_var``
        holds the locked sources, the profile terms, drift and target noise.
        WC: ``sum |A_i| T_i`` plus the other columns at their half-bands and the
        noise at ``coverage`` standard deviations.
        """
        from tolalloc.analysis import calibration  # it imports sensitivity

        bands = source_bands(study)
        half, sigma = bands.half, bands.sigma
        col = {s: i for i, s in enumerate(study.sources)}
        names = [s for s in study.sources if s in study.tolerances and study.tolerances[s].random]
        free = [s for s in names if not study.tolerances[s].locked]
        locked = [s for s in names if study.tolerances[s].locked]
        for name in free:
            if study.tolerances[name].profile not in (None, "constant"):
                raise StudyError(
                    "a rail profile must be locked to allocate after calibration",
                    str(study.path),
                    f"[tolerances] {name}",
                )
        fo = calibration.first_order(study, study.calibration)
        A, fixed_var, mean = calibration.surrogate_terms(study, fo, free)
        R = calibration.to_pixels(study, fo.R)
        R = R.reshape(-1, R.shape[-1])  # (2 m, K): x rows, then y
        cols = fo.columns
        groups = [[k for k, c in enumerate(cols.sources) if c == s] for s in locked]
        fi = [col[s] for s in free]
        locked_px = _locked_terms(R, cols, groups, method, coverage)
        if method == "rss":
            G = coverage * A * (sigma[fi] / half[fi])
            spread = coverage * np.sqrt(fixed_var)
        else:
            G = np.abs(A)
            band_half = np.sqrt(np.diag(cols.band))
            rest = np.setdiff1d(np.arange(len(cols.names)), [cols.names.index(s) for s in free])
            # The noise's variance per point (2, m), in px^2: only the diagonal of its
            # covariance enters a worst-case row, so the (2m)^2 matrix is never built.
            noise_var = calibration.to_pixels(study, calibration.to_pixels(study, fo.noise_var))
            noise_sd = np.sqrt(noise_var).reshape(-1)
            spread = np.abs(R[:, rest]) @ band_half[rest] + coverage * noise_sd
        return cls._assemble(
            study, method, coverage, free, locked, G, locked_px, spread, np.abs(mean), half[fi]
        )

    @classmethod
    def _assemble(cls, study, method, coverage, free, locked, G, locked_px, spread, mean, current):
        """The stack from its rows (x rows of every field point, then y), with the bounds
        and current half-widths of the free sources."""
        lower, upper = _bounds(study, free)
        m = len(study.field_mm)
        return cls(
            study=study,
            method=method,
            coverage=coverage,
            free=free,
            locked=locked,
            G=G,
            locked_px=locked_px,
            spread=spread,
            mean=mean,
            direction=np.repeat([0, 1], m),
            point=np.tile(np.arange(m), 2),
            lower=lower,
            upper=upper,
            current=current,
        )

    def stack(self, T) -> np.ndarray:
        """The stack of every row (px, shape (R,)) for free half-widths ``T`` (shape (F,))."""
        if self.method == "rss":
            return np.sqrt(np.sum((self.G * T) ** 2, axis=1) + self.spread**2) + self.mean
        return self.G @ T + self.spread + self.mean

    def slack(self, T, budget_px) -> np.ndarray:
        """How far each row's stack exceeds its budget (px, shape (R,); <= 0 where it fits)."""
        return self.stack(T) - np.asarray(budget_px)[self.direction]

    def insensitive(self) -> np.ndarray:
        """Which free sources the stack does not see (bool, shape (F,)).

        A source whose largest term at its upper bound is below 1e-10 of the largest
        source's: its Jacobian (after calibration, its residual's) is zero everywhere
        to rounding, so its band is free up to its cap.
        """
        if not self.free:
            return np.zeros(0, dtype=bool)
        effect = np.max(np.abs(self.G), axis=0, initial=0.0) * self.upper
        return effect <= 1e-10 * max(float(effect.max()), np.finfo(float).tiny)

    def within_bounds(self, T) -> bool:
        """Whether free half-widths ``T`` lie within ``[lower, upper]`` (to rounding)."""
        T = np.asarray(T, dtype=float)
        return bool(np.all(T >= self.lower * (1 - 1e-12)) and np.all(T <= self.upper * (1 + 1e-12)))


def _locked_terms(R, cols, groups, method: str, coverage: float) -> np.ndarray:
    """Each locked source's calibrated term per row, px, shape (R, K).

    A source's columns (a profile: all its terms) together: RSS ``coverage``
    standard deviations, WC the sum of ``|R_k|`` times each column's half-band.
    """
    if not groups:
        return np.zeros((len(R), 0))
    if method == "rss":
        var = [np.einsum("rk,kl,rl->r", R[:, g], cols.cov[np.ix_(g, g)], R[:, g]) for g in groups]
        return coverage * np.sqrt(np.column_stack(var))
    half = np.sqrt(np.diag(cols.band))
    return np.column_stack([np.abs(R[:, g]) @ half[g] for g in groups])


def _bounds(study, free):
    """Lower and upper half-width of each free source (drawing units, shape (F,) each).

    A source's ``min`` (default: one drawing step) and ``max`` (default: its kind's
    general tolerance, or ``loosest_factor`` times its current band where that is
    tighter); the lower bound also keeps a shifted mean strictly inside its band.
    Without ``loosest_factor`` neither bound depends on the current band, so every
    revision of a part has the same bounds.
    """
    settings = study.allocation
    lower, upper = [], []
    for name, kind in zip(study.sources, study.kinds, strict=True):
        if name not in free:
            continue
        tol = study.tolerances[name]
        lo = tol.min_band if tol.min_band is not None else settings.step(kind)
        lo = max(lo, abs(tol.shift) * (1 + 1e-9))
        hi, what = tol.max_band, "max"
        if hi is None:
            hi, what = settings.general(kind), f"[allocation] general_{kind}"
            if settings.loosest_factor is not None:
                hi = min(hi, settings.loosest_factor * tol.half_width)
                what += " or loosest_factor x band"
        if hi <= lo:
            raise StudyError(
                f"{what} ({hi:g}) must exceed min ({lo:g})", str(study.path), f"[tolerances] {name}"
            )
        lower.append(lo)
        upper.append(hi)
    return np.array(lower), np.array(upper)


class Surrogate:
    """The convex surrogate problem, compiled once per set of rows, re-solved per budget.

    The variables are the bands relative to their current values (``T = T0 x``),
    so that every variable, and every cone's auxiliary variable, is near 1:
    in raw drawing units Clarabel stalls ("inaccurate") on some budgets.
    """

    def __init__(self, stackup: Stackup):
        self.s = s = stackup
        self.budget = cp.Parameter(2)  # (x_px, y_px)
        self.x = cp.Variable(len(s.free))  # the free bands over their current values
        T0 = s.current
        self._cost = sum(
            s.study.cost_of(n).expression(self.x[i], T0[i]) for i, n in enumerate(s.free)
        )
        #: The rows in the problem (bool, shape (R,)); they only grow.
        self.rows = np.zeros(len(s.direction), dtype=bool)
        for T in (s.current, s.lower, s.upper):
            stack = s.stack(T)
            for d in (0, 1):
                idx = np.flatnonzero(s.direction == d)
                self.rows[idx[np.argsort(-stack[idx], kind="stable")[:START_ROWS]]] = True
        self._compile()

    def _compile(self):
        """The problem over the rows in :attr:`rows` (DPP: re-solved per budget without
        recompiling, until a row is added)."""
        s, T0, r = self.s, self.s.current, self.rows
        E = np.eye(2)[s.direction[r]]  # picks each row's budget
        rhs = E @ self.budget - s.mean[r]
        G = s.G[r] * T0
        if s.method == "rss":
            lhs = cp.norm(cp.hstack([G @ cp.diag(self.x), s.spread[r, None]]), axis=1)
        else:
            lhs = G @ self.x + s.spread[r]
        self.constraints = [lhs <= rhs, self.x >= s.lower / T0, self.x <= s.upper / T0]
        self.problem = cp.Problem(cp.Minimize(self._cost), self.constraints)

    def solve(self, budget_px) -> np.ndarray:
        """Optimal free half-widths (drawing units, shape (F,)) for a budget ``(x_px, y_px)``.

        Raises
        ------
        InfeasibleBudget
            Even the tightest bounds exceed the budget somewhere.
        NumericalError
            The solver did not reach an optimum.
        """
        budget_px = np.asarray(budget_px, dtype=float)
        if np.any(self.s.slack(self.s.lower, budget_px) > 0):
            raise InfeasibleBudget(explain_infeasible(self.s, budget_px))
        self.budget.value = budget_px
        while True:
            T = self._solve_rows()
            allowed = VIOLATION * budget_px[self.s.direction]
            over = ~self.rows & (self.s.slack(T, budget_px) > allowed)
            if not over.any():
                return T
            self.rows |= over
            self._compile()

    def _solve_rows(self) -> np.ndarray:
        """The optimum over the rows in :attr:`rows`, drawing units."""
        status, cause = None, None
        for options in SOLVER_ATTEMPTS:
            try:
                with warnings.catch_warnings():  # an inaccurate status is handled below
                    warnings.filterwarnings("ignore", "Solution may be inaccurate")
                    self.problem.solve(solver=SOLVER, **options)
                status = self.problem.status
            except cp.SolverError as exc:
                status, cause = "solver error", exc
            if status == cp.OPTIMAL:
                return np.clip(self.x.value * self.s.current, self.s.lower, self.s.upper)
        raise NumericalError(
            f"the solver returned {status!r}; no allocation is reported"
        ) from cause


def explain_infeasible(s: Stackup, budget_px, shown: int = 3) -> str:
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
            f"  {d} at ({p[0]:g}, {p[1]:g}) mm needs {need:.3g} px; " + ", ".join(_users(s, r))
        )
    return "\n".join(lines)


def _users(s: Stackup, r: int, shown: int = 4) -> list[str]:
    """The sources that use up row r: locked at their band, free at their min."""
    study = s.study
    parts = []
    for k, name in enumerate(s.locked):
        t = study.tolerances[name].half_width
        parts.append((s.locked_px[r, k], name, "locked", t))
    for i, name in enumerate(s.free):
        parts.append((abs(s.G[r, i]) * s.lower[i], name, "at its min", s.lower[i]))
    parts.sort(key=lambda p: -p[0])
    out = [
        f"{name} ({how}, {t:g} {study.drawing_units(name)}) {a:.3g} px"
        for a, name, how, t in parts[:shown]
    ]
    if s.mean[r] > 0:
        out.append(f"mean shifts and fixed values {s.mean[r]:.3g} px")
    return out
