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
#: exceeds this share of the budget.
HARMLESS_SHARE = 0.05
STEPS = ("sensitivity", "Monte Carlo", "Sobol", "allocation", "revision diff")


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
    timing : dict
        Seconds per step (names of :data:`STEPS`).
    raw_simulation : SimulationResult or None
        The same Monte Carlo without calibration (same seed), when the study is calibrated.
    calibration_terms : DataFrame or None
        :func:`~tolalloc.analysis.sensitivity.calibration_table`, when calibrated.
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
    timing: dict = field(default_factory=dict)
    raw_simulation: object = None
    calibration_terms: object = None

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
        one does not.

        Parameters
        ----------
        share : float
            Fraction of each direction's budget a source's error must exceed to bind.

        Returns
        -------
        dict or None
            ``yield`` and ``worst_px`` (p99.73 and max per direction), each as
            ``{"raw": ..., "calibrated": ...}``; ``harmless`` and ``binds``: lists
            of ``(source, raw_px, calibrated_px)``, largest first. None when the
            study is not calibrated.
        """
        if self.raw_simulation is None:
            return None
        sims = {"raw": self.raw_simulation, "calibrated": self.simulation}
        worst = {
            k: {d: {q: float(r.quantiles[d][q]) for q in ("p99_73", "max")} for d in "xy"}
            for k, r in sims.items()
        }
        t = self.calibration_terms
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

    def disagreements(self) -> list[str]:
        """Where the first-order ranking and the Sobol ranking tell different stories."""
        notes = []
        df = self.sobol.to_pandas()
        shares = self.first_order_shares()
        for d, direction in enumerate("xy"):
            sob = list(df[df.output == direction].name)
            order = np.argsort(-shares[d])
            first = [self.study.sources[i] for i in order if shares[d, i] > 0]
            for name in first[:3]:
                if name in sob and sob.index(name) >= 5:
                    notes.append(
                        f"{direction}: {name} is top 3 by first-order variance share but "
                        f"ranks {sob.index(name) + 1} by Sobol ST"
                    )
            for name in sob[:3]:
                if name not in first[:5]:
                    rank = first.index(name) + 1 if name in first else "last"
                    notes.append(
                        f"{direction}: {name} is top 3 by Sobol ST but ranks {rank} by "
                        "first-order variance share"
                    )
            s1 = df[df.output == direction].S1.clip(lower=0).sum()
            if s1 < 0.7:
                notes.append(
                    f"{direction}: first-order Sobol indices sum to {s1:.2f}: the worst error over "
                    "the field is far from additive in the sources (the worst point moves with the "
                    "error mix), so interactions matter and ST, not S1, ranks the sources"
                )
        return notes

    def to_dict(self) -> dict:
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
        }
        buys = self.calibration_buys()
        if buys is not None:
            out["calibration_buys"] = {
                "yield": buys["yield"],
                "worst_px": buys["worst_px"],
                "harmless": [r[0] for r in buys["harmless"]],
                "binds": [r[0] for r in buys["binds"]],
            }
        if self.allocation is not None:
            out["allocation"] = {
                k: self.allocation.to_dict()[k]
                for k in ("status", "cost", "cost_before", "verified_yield", "yield_ci")
            }
        elif self.allocation_error:
            out["allocation"] = {"status": "infeasible", "message": self.allocation_error}
        return out

    def to_html(self) -> str:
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
        An argument out of range, before any analysis runs.
    """
    from tolalloc.analysis.allocation import allocate, sweep
    from tolalloc.analysis.montecarlo import simulate
    from tolalloc.analysis.ranking import sobol

    arguments.study(study)
    # None means the default; a 0 is an error, not a request for the default.
    samples = DEFAULTS["samples"] if samples is None else arguments.sample_count("samples", samples)
    sobol_samples = (
        DEFAULTS["sobol_samples"]
        if sobol_samples is None
        else check_power_of_two(sobol_samples, "sobol_samples")
    )
    seed = arguments.seed("seed", seed)
    step = arguments.callback("step", step) or (lambda name: None)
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
    if study.allocation.enabled:
        b = max(study.budget.x_px, study.budget.y_px)
        review.sweep = sweep(study, 0.5 * b, 2.0 * b, DEFAULTS["sweep_points"])
        try:
            review.allocation = timed("allocation", lambda: allocate(study, seed=seed))
        except InfeasibleBudget as exc:
            review.allocation_error = str(exc)
    if study.parent is not None:
        timed("revision diff", lambda: _diff(review))
    return review


def _diff(review):
    from tolalloc.study.loader import load_study
    from tolalloc.study.revisions import diff

    try:
        review.parent = load_study(review.study.parent_path)
    except TolallocError as exc:
        review.diff_error = f"the parent revision could not be read: {exc}"
        return
    review.diff = diff(review.parent, review.study)
