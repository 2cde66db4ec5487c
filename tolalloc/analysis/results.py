"""Result objects: properties for the figures, ``to_pandas()`` for the tables,
``plot()`` for the pictures."""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import stats as sps

from tolalloc.analysis.stacks import stacks
from tolalloc.analysis.streaming import quantile

QUANTILES = {"p50": 0.50, "p95": 0.95, "p99": 0.99, "p99_73": 0.9973}
CONFIDENCE = 0.95


class SimulationResult:
    """Monte Carlo statistics of a study.

    Attributes
    ----------
    samples, seed : int
    yield_ : float
        Fraction of machines whose worst |error| over the field is within budget
        in both directions.
    yield_ci : (float, float)
        Wilson score interval at :data:`CONFIDENCE`.
    ppm_out : float
        Machines per million out of budget.
    quantiles : dict
        Per direction (``"x"``, ``"y"``): ``p50, p95, p99, p99_73, max`` of the
        worst |error| over the field, pixels.
    mean_px, std_px : ndarray, shape (m, 2)
        Per field point, the mean and standard deviation of the error (x, y px).
    """

    def __init__(self, study, seed, stats, auto=False):
        self.study, self.seed, self.auto = study, seed, auto
        self.samples = stats.n
        self.within = stats.within
        self.hist = stats.hist
        self.mean_px = stats.moments.mean
        self.std_px = stats.moments.std
        self.quantiles = {
            d: {k: quantile(stats.hist[i], q) for k, q in QUANTILES.items()} | {"max": stats.max[i]}
            for i, d in enumerate("xy")
        }
        self.stacks = {k: v.max(axis=1) for k, v in stacks(study).items()}

    @property
    def yield_(self) -> float:
        return self.within / self.samples

    @property
    def yield_ci(self) -> tuple[float, float]:
        ci = sps.binomtest(self.within, self.samples).proportion_ci(CONFIDENCE, method="wilson")
        return float(ci.low), float(ci.high)

    @property
    def ppm_out(self) -> float:
        return 1e6 * (1.0 - self.yield_)

    @property
    def budget_px(self) -> dict:
        return {"x": self.study.budget.x_px, "y": self.study.budget.y_px}

    @property
    def cpk(self) -> dict:
        """Per direction, min over the field of ``(budget - |mean|) / (3 std)``."""
        out = {}
        for i, d in enumerate("xy"):
            std = self.std_px[:, i]
            with np.errstate(divide="ignore"):
                c = (self.budget_px[d] - np.abs(self.mean_px[:, i])) / (3.0 * std)
            out[d] = float(c.min()) if np.all(std > 0) else None
        return out

    def direction(self, d: str) -> dict:
        i = "xy".index(d)
        q = self.quantiles[d]
        return {k: float(v) for k, v in q.items()} | {
            "wc_px": float(self.stacks["wc_px"][i]),
            "rss_px": float(self.stacks["rss_px"][i]),
            "bender_px": float(self.stacks["bender_px"][i]),
            "cpk": self.cpk[d],
            "budget_px": self.budget_px[d],
        }

    def to_dict(self) -> dict:
        """The ``--json`` form."""
        return {
            "samples": int(self.samples),
            "seed": int(self.seed),
            "auto": self.auto,
            "yield": self.yield_,
            "yield_ci": list(self.yield_ci),
            "ppm_out": self.ppm_out,
            "x": self.direction("x"),
            "y": self.direction("y"),
        }

    def to_pandas(self) -> pd.DataFrame:
        """One row per image direction; every column in pixels but ``cpk``."""
        rows = []
        for d in "xy":
            r = self.direction(d)
            rows.append(
                {"direction": d, "budget_px": r["budget_px"]}
                | {f"{k}_px": r[k] for k in (*QUANTILES, "max")}
                | {k: r[k] for k in ("wc_px", "rss_px", "bender_px", "cpk")}
            )
        return pd.DataFrame(rows).set_index("direction")

    def field_to_pandas(self) -> pd.DataFrame:
        """The distortion field: per point, mean and standard deviation of error."""
        P = self.study.field_mm
        return pd.DataFrame(
            {
                "x_mm": P[:, 0],
                "y_mm": P[:, 1],
                "mean_x_px": self.mean_px[:, 0],
                "std_x_px": self.std_px[:, 0],
                "mean_y_px": self.mean_px[:, 1],
                "std_y_px": self.std_px[:, 1],
            }
        )

    def plot(self):
        """Histograms of the worst error per direction and the distortion field."""
        from tolalloc.report.plots import plot_simulation

        return plot_simulation(self)
