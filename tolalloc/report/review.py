"""The design review: every analysis of a study in one run, and its verdict.

``run_review`` runs the first-order sensitivities, the Monte Carlo yield, the
Sobol ranking, the allocation (when the study's ``[allocation]`` is enabled)
and, when the study has a parent revision, the diff against it. The result
renders to one self-contained HTML report (:mod:`tolalloc.report.html`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from tolalloc.analysis.sampling import standard_deviation
from tolalloc.analysis.sensitivity import jacobian_px, sensitivity_table
from tolalloc.errors import TolallocError

DEFAULTS = {"samples": 50_000, "sobol_samples": 1024, "sweep_points": 12}
STEPS = ("sensitivity", "Monte Carlo", "Sobol", "allocation", "revision diff")


@dataclass
class Review:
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

    @property
    def verdict(self) -> str:
        """``"meets"``, ``"misses"`` or ``"marginal"`` (the target inside the yield interval)."""
        lo, hi = self.simulation.yield_ci
        target = self.study.budget.yield_target
        return "meets" if lo >= target else ("misses" if hi < target else "marginal")

    def top_sources(self, n=3) -> list[str]:
        """The sources with the largest total Sobol index of the combined output."""
        df = self.sobol.to_pandas()
        return list(df[df.output == "combined"].name[:n])

    def first_order_shares(self):
        """Per direction, each source's share of the first-order variance at the
        field point where that variance is largest. Shape (2, S)."""
        J = jacobian_px(self.study)
        sigma = np.array(
            [
                standard_deviation(self.study.tolerances[s]) if s in self.study.tolerances else 0.0
                for s in self.study.sources
            ]
        )
        v = (J * sigma) ** 2  # (2, m, S)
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


def run_review(study, samples=None, sobol_samples=None, seed=0, step=None) -> Review:
    """Run every analysis of ``study``; ``step(name)`` is called as each begins."""
    from tolalloc.analysis.allocation import InfeasibleBudget, allocate, sweep
    from tolalloc.analysis.montecarlo import simulate
    from tolalloc.analysis.ranking import sobol

    samples = samples or DEFAULTS["samples"]
    sobol_samples = sobol_samples or DEFAULTS["sobol_samples"]
    step = step or (lambda name: None)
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
