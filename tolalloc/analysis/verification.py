"""Verifying proposed bands on the exact model, and keeping the record of every
attempt an allocation made.

A verification decides ``yield >= target`` and may stop as soon as it is sure:

- *Sequential Monte Carlo* (the usual case). Blocks of
  :data:`~tolalloc.analysis.montecarlo.BLOCK_SIZE` machines are run in block
  order and, after each one, :class:`~tolalloc.analysis.sequential.SequentialTest`
  looks at the anytime-valid confidence sequence of the failure rate. The run
  passes once the yield's interval lies above the target, fails once it lies
  below, and stops *undecided* (the design is reported unverified) at a maximum
  sample size: :data:`SEQUENTIAL` ``["multiple"]`` times the machines a flawless
  design needs to pass (:func:`~tolalloc.analysis.sequential.samples_needed`),
  or the ``samples`` asked for if more (where the multiple exceeds ``["cap"]``,
  importance sampling is used instead).
  **Error rate**: the chance of passing a design whose true yield is below
  target is at most ``alpha`` (default 0.05), and so is the chance of failing one
  above it, however early the run stops (Ville's inequality; exact, no
  approximation).
- *Importance sampling* for demanding targets (``1 - target`` below
  :data:`RARE` ``["below"]``, or a sequential maximum beyond its cap), where
  plain Monte Carlo would need hundreds of thousands of machines:
  :func:`~tolalloc.analysis.rare.rare_failure_rate` at ``RARE["looks"]``
  growing sample sizes (each look adds a run on its own derived seed, pooled
  with the earlier ones). A look passes when the upper end of the failure
  rate's normal interval at level ``1 - alpha / looks`` is below
  ``1 - target`` and fails when its lower end is above it (Bonferroni over the
  looks), and decides nothing while fewer than ``RARE["min_ess"]`` effective
  failing samples were seen (the normal interval means little below that; a design
  so safe that every weight underflows, beyond about 38 standard deviations, is
  therefore left undecided). **Error rate**: at most ``alpha`` for either wrong
  verdict, to the accuracy of the normal approximation of the weighted mean.

Either way the verdict depends only on the seed: looks are at fixed block
counts (or fixed look sizes) in block order, never on how blocks are scheduled,
so the same seed gives the same bits on every backend and thread count. The
final verification (:meth:`Verifier.given`: the rounded bands, and the current
ones) runs on a *fresh* seed derived from the allocation's seed, so the bands
the bisection chose on one set of machines are judged on another.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import stats

from tolalloc.analysis.backends import LocalBackend, check_backend
from tolalloc.analysis.montecarlo import (
    BLOCK_SIZE,
    Progress,
    block_sizes,
    block_task,
    simulate,
)
from tolalloc.analysis.rare import RareEstimate, rare_failure_rate
from tolalloc.analysis.sequential import (
    FAIL,
    PASS,
    UNDECIDED,
    SequentialTest,
    SequentialVerdict,
    samples_needed,
)

if TYPE_CHECKING:
    from tolalloc.analysis.backends import DaskBackend
    from tolalloc.analysis.results import SimulationResult
    from tolalloc.study.loader import Study

#: Sequential Monte Carlo: the error rate, the maximum sample size as a multiple of
#: ``samples_needed(target, alpha)``, and its cap (machines).
SEQUENTIAL = {"alpha": 0.05, "multiple": 16, "cap": 2**18}
#: Importance sampling: used when ``1 - target`` is below ``below``; the first look's
#: machines, the looks and the growth of their cumulative sizes, and the effective
#: failing samples needed before a look may decide.
RARE = {"below": 1e-3, "samples": 16_384, "looks": 3, "growth": 4, "min_ess": 10.0}
SEQUENTIAL_MC, IMPORTANCE = "sequential", "importance"

#: spawn_key tag of the derived seeds; blocks of a run use ``(b,)``, never a pair.
_DERIVED = 0x7E51
_FINAL, _LOOK = 0, 1


def derived_seed(seed: int, purpose: int) -> int:
    """A seed for another stream of the study seed ``seed``.

    The 64-bit state of ``SeedSequence(seed, spawn_key=(_DERIVED, purpose))``: a
    child of ``seed`` that no block of a run seeded ``seed`` draws from (theirs
    have the one-element key ``(b,)``), so the streams are independent.
    """
    words = np.random.SeedSequence(seed, spawn_key=(_DERIVED, purpose)).generate_state(2)
    return int(words[0]) | int(words[1]) << 32


@dataclass
class Attempt:
    """One verification run, as the allocation's record lists it.

    Attributes
    ----------
    scale : float
        The surrogate scale s the bands were solved at (the budget times s).
    budget_px : tuple of float
        The surrogate budget ``(x, y)``, px.
    cost : float
        Cost of the bands tried, locked ones included.
    yield_, yield_ci
        The estimated yield and the interval the verdict was read from (the
        anytime-valid one of the sequential test, or the Bonferroni-adjusted
        normal one of importance sampling).
    passed : bool
        The interval's lower end clears the yield target.
    rounded : bool
        The bands were given (rounded, or the current ones), not solved for.
    current : bool
        The bands tried are the study's current ones.
    decision : str
        ``"pass"``, ``"fail"`` or ``"undecided"`` (the maximum sample size reached).
    samples : int
        Machines run.
    method : {"sequential", "importance"}
    seed : int
        The run's seed.
    """

    scale: float
    budget_px: tuple
    cost: float
    yield_: float
    yield_ci: tuple
    passed: bool
    rounded: bool = False
    current: bool = False
    decision: str = ""
    samples: int = 0
    method: str = SEQUENTIAL_MC
    seed: int = 0


@dataclass(frozen=True)
class Trial:
    """Free half-widths and their verification.

    Attributes
    ----------
    bands : ndarray, shape (F,)
        The free sources' half-widths, drawing units, in ``Stackup.free`` order.
    study : Study
        The study with these bands (and the locked ones) and the allocation's budget.
    simulation : SimulationResult or RareEstimate
        The machines run (``yield_``, ``yield_ci`` at 95 %, ``samples``): the
        Monte Carlo statistics up to where the sequential test stopped, or the
        pooled importance-sampling estimate.
    passed : bool
        The verdict is a pass.
    decision : str
        ``"pass"``, ``"fail"`` or ``"undecided"``.
    interval : (float, float)
        The yield interval the verdict was read from.
    seed : int
        The run's seed (for the final verification, the fresh one).
    method : {"sequential", "importance"}
    """

    bands: np.ndarray
    study: object
    simulation: object
    passed: bool
    decision: str = ""
    interval: tuple = (np.nan, np.nan)
    seed: int | None = None
    method: str = SEQUENTIAL_MC


@dataclass(frozen=True)
class Plan:
    """How a target is verified: ``method`` and the most machines it may run."""

    method: str
    max_samples: int


def plan(target: float, samples: int, alpha: float = SEQUENTIAL["alpha"]) -> Plan:
    """The method and maximum sample size for ``target`` (yield) given ``samples`` asked.

    Sequential Monte Carlo runs at most ``max(samples, multiple * needed)`` machines,
    rounded up to whole blocks (``needed = samples_needed(target, alpha)``); where
    ``1 - target`` is below ``RARE["below"]`` or ``multiple * needed`` exceeds the cap,
    importance sampling runs at most ``max(RARE["samples"] * growth ** (looks - 1),
    samples)`` machines, rounded up to a whole first look.
    """
    needed = samples_needed(target, alpha)
    sequential = SEQUENTIAL["multiple"] * needed
    if 1.0 - target >= RARE["below"] and sequential <= SEQUENTIAL["cap"]:
        most = max(samples, sequential)
        return Plan(SEQUENTIAL_MC, BLOCK_SIZE * math.ceil(most / BLOCK_SIZE))
    return Plan(IMPORTANCE, _rare_sizes(samples)[-1])


def _rare_sizes(samples: int) -> list[int]:
    """Cumulative machines at each importance-sampling look."""
    growth, looks = RARE["growth"], RARE["looks"]
    first = max(RARE["samples"], math.ceil(samples / growth ** (looks - 1)))
    return [first * growth**k for k in range(looks)]


class _Replay:
    """A backend handing back blocks already run, so that ``simulate`` folds and
    reports them exactly as a fixed run of that length (the same bits)."""

    def __init__(self, blocks):
        self.blocks = blocks

    def map(self, fn, study, jobs):
        if len(list(jobs)) != len(self.blocks):
            raise RuntimeError("replayed a different number of blocks than were run")
        yield from self.blocks

    def close(self):
        pass


def sequential(
    study: Study,
    seed: int,
    max_samples: int,
    alpha: float = SEQUENTIAL["alpha"],
    progress: Progress | None = None,
    backend: LocalBackend | DaskBackend | None = None,
) -> tuple[SimulationResult, SequentialVerdict]:
    """Monte Carlo blocks in block order, looked at after each, until a verdict.

    Parameters
    ----------
    study : Study
        Its budget decides failure and its ``yield_target`` is verified.
    seed : int
        The run's seed (blocks as :func:`~tolalloc.analysis.montecarlo.simulate`'s).
    max_samples : int
        Stop undecided at this many machines.
    alpha : float
        Error rate of the sequential test.
    progress : callable, optional
        ``progress(done, max_samples)`` after each block, machines.
    backend : LocalBackend or DaskBackend, optional

    Returns
    -------
    (SimulationResult, SequentialVerdict)
        The result equals ``simulate(study, verdict.samples, seed)`` bit for bit.
    """
    backend = LocalBackend() if backend is None else check_backend(backend)
    test = SequentialTest(study.budget.yield_target, alpha, max_samples)
    sizes = block_sizes(max_samples)
    # A batch of one block per worker: a stop wastes at most the rest of the batch,
    # computed alongside the block that decided.
    width = max(1, int(getattr(backend, "workers", 1)))
    blocks, verdict = [], None
    while verdict is None or verdict.decision is None:
        first = len(blocks)
        jobs = [(seed, first + k, n) for k, n in enumerate(sizes[first : first + width])]
        for block in backend.map(block_task, study, jobs):
            blocks.append(block)
            verdict = test.update(block.n, block.n - block.within)
            if progress is not None:
                progress(verdict.samples, max_samples)
            if verdict.decision is not None:
                break
    replay = _Replay(blocks)
    return simulate(study, verdict.samples, seed, backend=replay), verdict


def importance(
    study: Study,
    seed: int,
    samples: int,
    alpha: float = SEQUENTIAL["alpha"],
    progress: Progress | None = None,
    backend: LocalBackend | DaskBackend | None = None,
) -> tuple[RareEstimate, str, tuple[float, float]]:
    """Importance sampling at growing sizes until a verdict (see the module's notes).

    Parameters
    ----------
    study : Study
    seed : int
        Look ``k`` runs on ``derived_seed(seed, 1 + k)``.
    samples : int
        The machines asked for; the last look reaches at least this many.
    alpha : float
        Error rate over all looks.
    progress : callable, optional
        ``progress(done, planned)`` after each look, machines.
    backend : LocalBackend or DaskBackend, optional

    Returns
    -------
    (RareEstimate, str, (float, float))
        The pooled estimate (95 % interval), the decision and the yield interval
        it was read from.
    """
    target = study.budget.yield_target
    sizes = _rare_sizes(samples)
    z = stats.norm.ppf(1.0 - alpha / (2 * len(sizes)))
    sums = np.zeros(3)  # n, sum w 1[fail], sum (w 1[fail])^2
    done = 0
    for k, size in enumerate(sizes):
        est = rare_failure_rate(study, size - done, derived_seed(seed, _LOOK + k), backend=backend)
        sums += _sums(est)
        done = size
        if progress is not None:
            progress(done, sizes[-1])
        pooled, lo, hi = _pool(sums, z)
        decision = None
        if pooled.effective_samples >= RARE["min_ess"]:
            decision = PASS if hi < 1.0 - target else (FAIL if lo > 1.0 - target else None)
        if decision is not None:
            break
    return pooled, decision or UNDECIDED, (1.0 - hi, 1.0 - lo)


def _sums(est: RareEstimate) -> np.ndarray:
    """The sums a RareEstimate was made from (its interval half-width gives the variance)."""
    n, p = est.samples, est.failure_rate
    se = (est.failure_ci[1] - p) / stats.norm.ppf(0.975)
    return np.array([n, p * n, n * (se * se * n + p * p)])


def _pool(sums, z: float):
    """The estimate of pooled sums (95 % interval), and the failure interval at ``z``."""
    n, s1, s2 = sums
    n, s1, s2 = float(n), float(s1), float(s2)
    p = s1 / n
    se = math.sqrt(max(s2 / n - p * p, 0.0) / n)
    half = stats.norm.ppf(0.975) * se
    ess = s1 * s1 / s2 if s2 > 0 else 0.0
    est = RareEstimate(int(n), p, (max(p - half, 0.0), p + half), ess)
    return est, max(p - z * se, 0.0), p + z * se


class Verifier:
    """Solves the surrogate at a scale of the budget and verifies bands.

    Parameters
    ----------
    base : Study
        The study with the allocation's budget and yield target.
    surrogate : Surrogate
        The compiled problem of ``base``.
    samples : int
        Machines a verification may reach before it reports the design unverified:
        at least this many (see :func:`plan` for the maximum the target sets).
    seed : int
        Seed of the bisection's runs (every run the same machines, so that
        attempts differ only by their bands). The final verification
        (:meth:`given`) runs on ``final_seed = derived_seed(seed, 0)``.
    progress : callable, optional
        ``progress(done, planned)`` in machines, during each run.
    backend : LocalBackend or DaskBackend, optional
    alpha : float
        Error rate of each verification (see the module's notes).

    Attributes
    ----------
    attempts : list of Attempt
        Every verification run, in order.
    plan : Plan
        The method and maximum sample size of every run.
    final_seed : int
    solve_s : float
        Time spent in the solver, s.
    """

    def __init__(
        self,
        base,
        surrogate,
        samples,
        seed,
        progress=None,
        backend=None,
        alpha=SEQUENTIAL["alpha"],
    ):
        self.base, self.surrogate = base, surrogate
        self.stack = surrogate.s
        self.budget = np.array([base.budget.x_px, base.budget.y_px])
        self.target = base.budget.yield_target
        self.locked = {n: base.tolerances[n].half_width for n in self.stack.locked}
        self.samples, self.seed, self.alpha = samples, seed, alpha
        self.final_seed = derived_seed(seed, _FINAL)
        self.plan = plan(self.target, samples, alpha)
        self.progress, self.backend = progress, backend
        self.attempts: list[Attempt] = []
        self.solve_s = 0.0

    def bands(self, T) -> dict:
        """Source to half-width for free half-widths ``T``, the locked sources included."""
        return dict(zip(self.stack.free, (float(t) for t in T), strict=True)) | self.locked

    def at_scale(self, scale: float) -> Trial:
        """The surrogate optimum at ``scale`` times the budget, verified on ``seed``.

        Raises
        ------
        InfeasibleBudget
            No bands within the bounds meet the scaled budget.
        """
        t0 = time.perf_counter()
        T = self.surrogate.solve(scale * self.budget)
        self.solve_s += time.perf_counter() - t0
        return self._verify(T, scale, rounded=False, current=False, seed=self.seed)

    def given(self, T, scale: float, current: bool = False) -> Trial:
        """Given free half-widths ``T`` (rounded, or the current ones), verified on the
        fresh ``final_seed``."""
        T = np.asarray(T, dtype=float)
        return self._verify(T, scale, rounded=True, current=current, seed=self.final_seed)

    def run(self, study, seed: int) -> tuple:
        """Verify ``study`` (its bands, budget and target): (result, decision, interval)."""
        if self.plan.method == IMPORTANCE:
            return importance(study, seed, self.samples, self.alpha, self.progress, self.backend)
        sim, verdict = sequential(
            study, seed, self.plan.max_samples, self.alpha, self.progress, self.backend
        )
        return sim, verdict.decision, verdict.yield_interval

    def _verify(self, T, scale, rounded, current, seed) -> Trial:
        bands = self.bands(T)
        trial = self.base.with_bands(bands)
        result, decision, interval = self.run(trial, seed)
        passed = decision == PASS
        self.attempts.append(
            Attempt(
                scale=scale,
                budget_px=tuple(float(b) for b in scale * self.budget),
                cost=self.base.cost(bands),
                yield_=float(result.yield_),
                yield_ci=tuple(float(v) for v in interval),
                passed=passed,
                rounded=rounded,
                current=current,
                decision=decision,
                samples=int(result.samples),
                method=self.plan.method,
                seed=seed,
            )
        )
        return Trial(T, trial, result, passed, decision, interval, seed, self.plan.method)
