"""The design review: every analysis of a study in one run, and its verdict.

``run_review`` runs the first-order sensitivities, the Monte Carlo yield, the
Sobol ranking, the allocation (when the study's ``[allocation]`` is enabled)
and, when the study has a parent revision, the diff against it. The result
renders to one self-contained HTML report (:mod:`tolalloc.report.html`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from tolalloc import arguments
from tolalloc.analysis.moments import source_bands
from tolalloc.analysis.ranking import check_power_of_two
from tolalloc.analysis.sensitivity import jacobian_px, sensitivity_table
from tolalloc.errors import InfeasibleBudget, TolallocError

if TYPE_CHECKING:
    from tolalloc.study.loader import Study

DEFAULTS = {"samples": 50_000, "sobol_samples": 1024, "sweep_points": 12}
#: A source still binds after calibration when its error at its half-band
#: exceeds this share of the budget. Why 5 %: in the RSS stack the allocation
#: meets, a term ``a`` moves a stack at the budget ``B`` by ``B - sqrt(B^2 - a^2)``,
#: about ``a^2 / 2B``: 0.125 % of the budget at ``a = 0.05 B``, below what the
#: Monte Carlo resolves or a drawing step changes, and twenty such sources
#: together by at most 2.5 %. Above it the term starts to count (1 % at 14 %).
#: A worst-case stack (``method = "wc"``) adds terms linearly, so each harmless
#: source there may still take up to 5 % of the budget: the list is then the
#: sources that matter most, not the only ones that matter.
HARMLESS_SHARE = 0.05
#: Machines that check the raw first-order optimum's yield in "What calibration buys".
COST_CHECK_SAMPLES = 8192
STEPS = ("sensitivity", "Monte Carlo", "Sobol", "band yield", "allocation", "revision diff")
#: A source's band-weighted first-order rank and its Sobol ST rank disagree when
#: they differ by more than this many places ...
RANK_GAP = 3
#: ... and it is among this many first of either ranking and not negligible by both:
#: below that share of the first-order variance and of ST (or ST's interval covering
#: zero) ranks are noise.
RANK_TOP = 10
NEGLIGIBLE = 0.01
#: Yield against band: how many sources (the largest first-order variances), and
#: machines in their one common sample (the review's first blocks: same seed; 4096
#: keeps the step at a fifth of a second, yields to +-0.9 % at 90 %).
BAND_YIELD = {"top": 4, "samples": 4096}


def source_label(study, name: str) -> str:
    """A source as the drawings name it: ``"eps56x (mounting face flatness, LS-2041)"``.

    Parameters
    ----------
    study : Study
        The study the source belongs to.
    name : str
        The source.

    Returns
    -------
    str
        The name, with its part description and drawing when the study gives them.
    """
    tol = study.tolerances.get(name)
    what = [getattr(tol, k, None) for k in ("description", "drawing")]
    what = [w for w in what if w]
    return f"{name} ({', '.join(what)})" if what else name


@dataclass
class Review:
    """Every analysis of a study for its design review, and the verdict.

    Attributes
    ----------
    study : Study
        The study reviewed.
    seed : int
        Seed of every random analysis.
    samples : int
        Monte Carlo machines.
    sobol_samples : int
        SALib's N of the ranking.
    sensitivity : DataFrame
        :func:`~tolalloc.analysis.sensitivity.sensitivity_table` of the study.
    simulation : SimulationResult
        The Monte Carlo run.
    sobol : SobolResult
        The Sobol ranking.
    allocation : AllocationResult or None
        The allocation, when the study's ``[allocation]`` is enabled and feasible.
    allocation_error : str or None
        Why no bands meet the budget, when the allocation is infeasible.
    sweep : DataFrame or None
        Cost against budget, with the allocation.
    parent : Study or None
        The parent revision, when the study names one and it loads.
    diff : DataFrame or None
        The diff against the parent.
    diff_error : str or None
        Why the parent could not be read.
    revision : dict or None
        When the study has a parent: ``parent_state`` and ``parent_check`` of
        :func:`~tolalloc.study.loader.check_parent`, and, when the parent loads, the
        comparison of :func:`revision_comparison`.
    timing : dict
        Seconds per step (names of :data:`STEPS`).
    raw_simulation : SimulationResult or None
        The same Monte Carlo without calibration (same seed), when the study is calibrated.
    calibration_terms : DataFrame or None
        :func:`~tolalloc.analysis.sensitivity.calibration_table`, when calibrated.
    calibration_costs : dict or None
        :func:`calibration_costs`, when calibrated and the allocation is enabled.
    band_yield : DataFrame or None
        :func:`~tolalloc.analysis.band_yield.yield_against_band` of the top sources
        (raw errors: None for a calibrated study).
    """

    study: object
    seed: int
    samples: int
    sobol_samples: int
    sensitivity: object
    simulation: object
    sobol: object
    allocation: object = None
    allocation_error: str | None = None
    sweep: object = None
    parent: object = None
    diff: object = None
    diff_error: str | None = None
    revision: dict | None = None
    timing: dict = field(default_factory=dict)
    raw_simulation: object = None
    calibration_terms: object = None
    calibration_costs: dict | None = None
    band_yield: object = None

    @property
    def calibration(self) -> str:
        """The calibration assumed, as ``--calibration`` spells it (``none``: raw errors)."""
        return self.simulation.calibration

    def calibration_buys(self, share: float = HARMLESS_SHARE) -> dict | None:
        """What the study's calibration buys: raw against calibrated, per source.

        A source (a rail profile: its largest term) is judged by the largest
        error it gives at its half-band over the field, in pixels, against
        ``share`` of the budget in that direction: it *still binds* when that
        error after calibration exceeds it in some direction, and calibration
        *makes it harmless* when the raw error exceeded it and the calibrated
        one does not. A source's drift (its own column of the calibration table)
        is not its band and is left out, as in the sensitivity table.

        Parameters
        ----------
        share : float
            Fraction of each direction's budget a source's error must exceed to bind.

        The 5 % default is argued at :data:`HARMLESS_SHARE`.

        Returns
        -------
        dict or None
            ``yield`` and ``worst_px`` (p99.73 and max per direction), each as
            ``{"raw": ..., "calibrated": ...}``; ``harmless`` and ``binds``: lists
            of ``(source, raw_px, calibrated_px)``, largest first; ``cost``:
            :func:`calibration_costs` (None without an allocation). None when
            the study is not calibrated.
        """
        if self.raw_simulation is None:
            return None
        sims = {"raw": self.raw_simulation, "calibrated": self.simulation}
        worst = {
            k: {d: {q: float(r.quantiles[d][q]) for q in ("p99_73", "max")} for d in "xy"}
            for k, r in sims.items()
        }
        t = self.calibration_terms
        t = t[t.term != "drift"]  # a source's drift is not its band, and is never allocated
        per = t.groupby(["source", "direction"], sort=False)[["raw_band_px", "calibrated_band_px"]]
        per = per.max().unstack("direction")  # a profile: its largest term
        b = self.study.budget
        limit = share * np.array([min(b.x_px, 1e300), min(b.y_px, 1e300)])
        raw = per["raw_band_px"][["x", "y"]].to_numpy()
        cal = per["calibrated_band_px"][["x", "y"]].to_numpy()
        binds = np.any(cal > limit, axis=1)
        harmless = ~binds & np.any(raw > limit, axis=1)

        def listed(mask, values):
            rows = [(n, float(raw[i].max()), float(cal[i].max())) for i, n in enumerate(per.index)]
            rows = [r for r, m in zip(rows, mask, strict=True) if m]
            return sorted(rows, key=lambda r: -r[values])

        return {
            "yield": {k: r.yield_ for k, r in sims.items()},
            "worst_px": worst,
            "harmless": listed(harmless, 1),
            "binds": listed(binds, 2),
            "share": share,
            "cost": self.calibration_costs,
        }

    @property
    def verdict(self) -> str:
        """``"meets"``, ``"misses"`` or ``"marginal"`` (the target inside the yield interval)."""
        lo, hi = self.simulation.yield_ci
        target = self.study.budget.yield_target
        return "meets" if lo >= target else ("misses" if hi < target else "marginal")

    def top_sources(self, n: int = 3) -> list[str]:
        """The sources with the largest total Sobol index of the combined output.

        Parameters
        ----------
        n : int
            How many.

        Returns
        -------
        list of str
            Source names, largest ST first.
        """
        n = arguments.positive_int("n", n)
        df = self.sobol.to_pandas()
        return list(df[df.output == "combined"].name[:n])

    def first_order_shares(self) -> np.ndarray:
        """Per direction, each source's share of the first-order variance at the
        field point where that variance is largest. Shape (2, S)."""
        J = jacobian_px(self.study)
        v = (J * source_bands(self.study).sigma) ** 2  # (2, m, S)
        worst = v.sum(axis=2).argmax(axis=1)
        shares = v[[0, 1], worst]
        total = shares.sum(axis=1, keepdims=True)
        return np.divide(shares, total, out=np.zeros_like(shares), where=total > 0)

    def rank_disagreements(self, gap: int = RANK_GAP, top: int = RANK_TOP) -> list[dict]:
        """Sources whose band-weighted first-order rank and Sobol ST rank differ by more
        than ``gap`` places, among the ``top`` first of either ranking, per direction.

        The first-order rank orders the random sources by their share of the
        first-order variance (:meth:`first_order_shares`: the Jacobian times each
        source's actual spread) at the field point where it is largest; the ST rank
        orders them by the total Sobol index of the worst error over the field in
        that direction. Equal shares share a rank (the best of them), so symmetric
        sources never disagree with each other; the sources with no first-order share
        share the last places. A source negligible by both (share and ST below
        :data:`NEGLIGIBLE`, or ST's interval covering zero) is not compared.

        Parameters
        ----------
        gap : int
            Places two ranks may differ by before they disagree.
        top : int
            Only sources ranked at most ``top`` by either are compared.

        Returns
        -------
        list of dict
            ``direction``, ``name``, ``first_order_rank`` and ``first_order_tied_to``
            (the places its share holds, equal to each other unless tied), ``st_rank``
            (1 is the largest), ``places`` (how far the ST rank lies outside them),
            ``share`` (fraction of the first-order variance) and ``st``; the largest
            difference first.
        """
        gap = arguments.positive_int("gap", gap)
        top = arguments.positive_int("top", top)
        df = self.sobol.to_pandas()
        shares = dict(zip(self.study.sources, self.first_order_shares().T, strict=True))
        found = []
        for d, direction in enumerate("xy"):
            sob = df[df.output == direction]
            st = dict(zip(sob.name, sob.ST, strict=True))
            st_matters = dict(zip(sob.name, (sob.ST >= NEGLIGIBLE) & ~sob.ST_zero, strict=True))
            names = list(st)  # every random source (a profile: its group), largest ST first
            share = np.array([shares[n][d] if n in shares else 0.0 for n in names])
            for st_rank, (name, s) in enumerate(zip(names, share, strict=True), 1):
                # Equal shares (symmetric sources, or none) hold the places lo..hi
                # between them, in whichever order ST puts them.
                lo = 1 + int(np.sum(share > s * (1 + 1e-9) + 1e-15))
                hi = int(np.sum(share >= s * (1 - 1e-9) - 1e-15))
                places = max(lo - st_rank, st_rank - hi, 0)
                matters = s >= NEGLIGIBLE or st_matters[name]
                if matters and min(st_rank, lo) <= top and places > gap:
                    found.append(
                        {
                            "direction": direction,
                            "name": name,
                            "first_order_rank": lo,
                            "first_order_tied_to": hi,
                            "st_rank": st_rank,
                            "places": places,
                            "share": float(s),
                            "st": float(st[name]),
                        }
                    )
        return sorted(found, key=lambda r: -r["places"])

    def disagreements(self) -> list[str]:
        """Where the band-weighted first-order ranking and the Sobol ranking tell different
        stories: one sentence per :meth:`rank_disagreements` entry."""
        notes = []
        for r in self.rank_disagreements():
            why = (
                "the worst error over the field depends on it more than its linear share says "
                "(interactions, or the worst point moving)"
                if r["st_rank"] < r["first_order_rank"]
                else "the worst error over the field depends on it less than its linear share "
                "at the worst point says"
            )
            lo, hi = r["first_order_rank"], r["first_order_tied_to"]
            notes.append(
                f"{r['direction']}: {source_label(self.study, r['name'])} ranks "
                f"{lo if lo == hi else f'{lo}-{hi} (tied)'} by band-weighted first-order variance "
                f"({100 * r['share']:.1f} %) but {r['st_rank']} by Sobol ST ({r['st']:.3f}): {why}"
            )
        return notes

    def s1_sums(self) -> dict:
        """Per direction, the sum of the first-order Sobol indices (negative ones as 0).

        Well below 1 even for a linear machine: the worst |error| over the field folds
        the errors' signs and its worst point moves with the error mix, so it is not
        additive in the sources and S1 understates each of them.
        """
        df = self.sobol.to_pandas()
        return {d: float(df[df.output == d].S1.clip(lower=0).sum()) for d in "xy"}

    def to_dict(self) -> dict:
        """The review as ``review --json`` prints it (JSON types only)."""
        sim = self.simulation.to_dict()
        out = {
            "study": str(self.study.path),
            "verdict": self.verdict,
            "yield": sim["yield"],
            "yield_ci": sim["yield_ci"],
            "yield_target": self.study.budget.yield_target,
            "worst_px": {d: sim[d]["max"] for d in "xy"},
            "p99_73_px": {d: sim[d]["p99_73"] for d in "xy"},
            "top_sources": self.top_sources(),
            "samples": self.samples,
            "sobol_samples": self.sobol_samples,
            "seed": self.seed,
            "calibration": self.calibration,
            "rank_disagreements": self.rank_disagreements(),
        }
        buys = self.calibration_buys()
        if buys is not None:
            out["calibration_buys"] = {
                "yield": buys["yield"],
                "worst_px": buys["worst_px"],
                "harmless": [r[0] for r in buys["harmless"]],
                "binds": [r[0] for r in buys["binds"]],
                "cost": buys["cost"],
            }
        if self.allocation is not None:
            out["allocation"] = {
                k: self.allocation.to_dict()[k]
                for k in (
                    "status",
                    "cost",
                    "cost_before",
                    "verified_yield",
                    "yield_ci",
                    "verdict_ci",
                    "verified_samples",
                )  # fmt: skip
            }
        elif self.allocation_error:
            out["allocation"] = {"status": "infeasible", "message": self.allocation_error}
        if self.revision is not None:
            out["revision"] = self.revision
        return out

    def to_html(self) -> str:
        """The self-contained HTML report (what ``review`` writes), as text."""
        from tolalloc.report.html import render

        return render(self)


def run_review(
    study: Study,
    samples: int | None = None,
    sobol_samples: int | None = None,
    seed: int = 0,
    step: Callable[[str], None] | None = None,
) -> Review:
    """Run every analysis of ``study`` for the design review.

    Parameters
    ----------
    study : Study
        The loaded study (:func:`tolalloc.load_study`).
    samples : int, optional
        Monte Carlo machines (>= 1); default ``DEFAULTS["samples"]``.
    sobol_samples : int, optional
        SALib's N for the Sobol ranking, a power of two; default
        ``DEFAULTS["sobol_samples"]``.
    seed : int
        Random seed (>= 0) of the Monte Carlo, the Sobol ranking and the allocation.
    step : callable, optional
        ``step(name)`` is called as each analysis begins (a name of ``STEPS``).

    Returns
    -------
    Review
        Every analysis's result; ``to_html()`` renders the report.

    Raises
    ------
    ParameterError
        An argument out of range, or a Sobol ranking too long for the field
        (``sobol_samples``), before any analysis runs.
    StudyError
        (``[field]``) A field too large for the allocation's surrogate, with
        ``[allocation]`` enabled, before any analysis runs.
    """
    from tolalloc.analysis.allocation import allocate, sweep
    from tolalloc.analysis.montecarlo import simulate
    from tolalloc.analysis.ranking import check_sobol, sobol
    from tolalloc.analysis.stacks import check_surrogate_size
    from tolalloc.errors import ParameterError

    arguments.study(study)
    # None means the default; a 0 is an error, not a request for the default.
    samples = DEFAULTS["samples"] if samples is None else arguments.sample_count("samples", samples)
    sobol_samples = (
        DEFAULTS["sobol_samples"]
        if sobol_samples is None
        else check_power_of_two(sobol_samples, "sobol_samples")
    )
    seed = arguments.seed("seed", seed)
    step = arguments.callback("step", step, 1) or (lambda name: None)
    # Sizes the Sobol ranking or the allocation would refuse, before the other analyses run.
    try:
        check_sobol(study, sobol_samples)
    except ParameterError as exc:  # the ranking's samples are the review's sobol_samples
        name = "sobol_samples" if exc.parameter == "samples" else exc.parameter
        raise ParameterError(name, exc.detail) from None
    if study.allocation.enabled:
        check_surrogate_size(study)
    timing = {}

    def timed(name, fn):
        step(name)
        t = time.perf_counter()
        value = fn()
        timing[name] = time.perf_counter() - t
        return value

    table = timed("sensitivity", lambda: sensitivity_table(study))
    sim = timed("Monte Carlo", lambda: simulate(study, samples, seed))
    sob = timed("Sobol", lambda: sobol(study, sobol_samples, seed))
    review = Review(study, seed, samples, sobol_samples, table, sim, sob, timing=timing)
    if study.calibration.model != "none":
        from tolalloc.analysis.sensitivity import calibration_table

        t = time.perf_counter()
        review.raw_simulation = simulate(study.with_calibration("none"), samples, seed)
        review.calibration_terms = calibration_table(study)
        timing["Monte Carlo"] += time.perf_counter() - t
    else:
        review.band_yield = timed("band yield", lambda: _band_yield(study, samples, seed))
    if study.allocation.enabled:
        b = max(study.budget.x_px, study.budget.y_px)
        review.sweep = sweep(study, 0.5 * b, 2.0 * b, DEFAULTS["sweep_points"])
        try:
            review.allocation = timed("allocation", lambda: allocate(study, seed=seed))
        except InfeasibleBudget as exc:
            review.allocation_error = str(exc)
    if review.raw_simulation is not None and study.allocation.enabled:
        t = time.perf_counter()
        review.calibration_costs = calibration_costs(study, review.allocation, seed)
        timing["calibration costs"] = time.perf_counter() - t
    if study.parent is not None:
        timed("revision diff", lambda: _diff(review))
    return review


def calibration_costs(study, allocation=None, seed: int = 0) -> dict:
    """Allocation cost raw against calibrated, at the study's budget, without a second allocation.

    A verified allocation of the raw study would double the review's time, so
    the raw side is its first-order optimum: the surrogate's cheapest bands at
    the budget (scale 1), not verified, its yield checked on
    :data:`COST_CHECK_SAMPLES` machines of the raw exact model (a yield below
    the target means the verified raw allocation costs more). The calibrated
    side gives the same first-order optimum (the allocation's first attempt,
    at scale 1) and the verified allocation's cost.

    Parameters
    ----------
    study : Study
        The calibrated study.
    allocation : AllocationResult, optional
        Its allocation (None when infeasible: the calibrated optimum is then solved here).
    seed : int
        Seed of the raw optimum's check.

    Returns
    -------
    dict
        ``current`` (the drawing's cost now); ``raw`` and ``calibrated``, each
        ``first_order`` (cost, None when infeasible at the budget); ``raw`` adds
        ``yield`` and ``yield_ci`` of its bands (``samples`` machines);
        ``calibrated`` adds ``allocated`` and ``status`` (the verified allocation,
        None without one). ``budget_px`` is the budget (x, y).
    """
    from tolalloc.analysis.montecarlo import simulate
    from tolalloc.analysis.surrogate import Stackup, Surrogate

    budget = (study.budget.x_px, study.budget.y_px)

    def first_order(s):
        stack = Stackup.of(s, s.allocation.method, s.allocation.coverage)
        try:
            T = Surrogate(stack).solve(budget)
        except InfeasibleBudget:
            return None
        return dict(zip(stack.free, (float(t) for t in T), strict=True))

    raw = study.with_calibration("none")
    bands = first_order(raw)
    out = {"current": float(study.cost()), "budget_px": [float(b) for b in budget]}
    out["raw"] = {"first_order": None, "yield": None, "yield_ci": None, "samples": 0}
    if bands is not None:
        check = simulate(raw.with_bands(bands), COST_CHECK_SAMPLES, seed)
        out["raw"] = {
            "first_order": float(raw.cost(bands)),
            "yield": float(check.yield_),
            "yield_ci": [float(v) for v in check.yield_ci],
            "samples": COST_CHECK_SAMPLES,
        }
    # The bisection starts at scale 1: its first unrounded attempt there is the optimum.
    at_one = [a for a in getattr(allocation, "attempts", ()) if a.scale == 1.0 and not a.rounded]
    if at_one:
        cal_first = float(at_one[0].cost)
    else:
        cal_bands = first_order(study)
        cal_first = None if cal_bands is None else float(study.cost(cal_bands))
    out["calibrated"] = {
        "first_order": cal_first,
        "allocated": None if allocation is None else float(allocation.cost),
        "status": None if allocation is None else allocation.status,
    }
    return out


def _band_yield(study, samples, seed):
    """Yield against band of the top sources on one common sample, the first machines
    of the review's Monte Carlo (raw errors: an uncalibrated study only)."""
    from tolalloc.analysis.band_yield import scalable_sources, yield_against_band

    if not scalable_sources(study):
        return None
    return yield_against_band(
        study, samples=min(samples, BAND_YIELD["samples"]), seed=seed, top=BAND_YIELD["top"]
    )


def _diff(review):
    """The revision diff and comparison (only for a study with a parent).

    The parent is the file as it is now: the revision records only its SHA-256,
    so when that differs the comparison still runs against the current parent,
    and says so (``revision["parent_check"]``, a StudyWarning); a missing parent
    leaves only the message.
    """
    import warnings
    from dataclasses import replace

    from tolalloc.analysis.montecarlo import simulate
    from tolalloc.study.loader import check_parent, load_study
    from tolalloc.study.revisions import diff
    from tolalloc.study.types import StudyWarning

    study = review.study
    state, message = check_parent(study)
    review.revision = {"parent_state": state, "parent_check": message}
    try:
        with warnings.catch_warnings():  # the parent's own warnings belong to its own review
            warnings.simplefilter("ignore", StudyWarning)
            review.parent = load_study(study.parent_path)
    except TolallocError as exc:
        review.diff_error = f"the parent revision could not be read: {exc}"
        return
    review.diff = diff(review.parent, study, check=False)
    review.diff.attrs["parent_check"] = message
    # The parent judged at this revision's budget, on the same machines (same seed
    # and count: common random numbers where the sources agree), so the two
    # columns differ by the bands only.
    parent = replace(review.parent, budget=study.budget)
    parent_sim = simulate(parent, review.samples, review.seed)
    review.revision |= revision_comparison(review, parent_sim)


def revision_comparison(review, parent_simulation) -> dict:
    """The parent and the revision side by side, as a whole, at the revision's budget.

    Parameters
    ----------
    review : Review
        The revision's review (its ``parent`` and ``diff`` set).
    parent_simulation : SimulationResult
        The parent simulated at the revision's budget with the review's seed and samples.

    Returns
    -------
    dict
        ``parent`` and ``revision``: each ``revision`` (name), ``budget_px`` (its own
        budget, x and y), ``verdict``, ``yield``, ``yield_ci``, ``worst_px``
        (``{"x": {"p99_73", "max"}, "y": ...}``, px) and ``cost``; ``judged_at``
        (the budget both are judged at, px), ``yield_target``, ``samples``, ``seed``
        and ``changes`` (diff rows per change).
    """
    from tolalloc.jsonable import clean

    study, parent = review.study, review.parent
    target = study.budget.yield_target

    def side(s, sim):
        return {
            "revision": s.revision,
            "budget_px": [clean(s.budget.x_px), clean(s.budget.y_px)],
            "verdict": _verdict(sim.yield_ci, target),
            "yield": float(sim.yield_),
            "yield_ci": [float(v) for v in sim.yield_ci],
            "worst_px": {
                d: {q: float(sim.quantiles[d][q]) for q in ("p99_73", "max")} for d in "xy"
            },
            "cost": float(s.cost()),
        }

    return {
        "parent": side(parent, parent_simulation),
        "revision": side(study, review.simulation),
        "judged_at": [clean(study.budget.x_px), clean(study.budget.y_px)],
        "yield_target": target,
        "samples": review.samples,
        "seed": review.seed,
        "changes": review.diff.attrs["counts"],
    }


def _verdict(ci, target) -> str:
    """:attr:`Review.verdict`'s rule for any yield interval."""
    lo, hi = ci
    return "meets" if lo >= target else ("misses" if hi < target else "marginal")
