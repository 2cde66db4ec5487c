"""Result objects: properties for the figures, ``to_pandas()`` for the tables,
``plot()`` for the pictures."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from scipy import stats as sps

from tolalloc.analysis.streaming import quantile

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from tolalloc.analysis.montecarlo import BlockStats
    from tolalloc.study.loader import Study


def _finite(value):
    """An unset budget (``inf``) and what follows from it, as JSON's null."""
    return None if value is None or not np.isfinite(value) else value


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
    stacks : dict
        ``wc_px``, ``rss_px``, ``bender_px``: the first-order stacks at their
        worst field point, arrays of shape (2,) (x, y px).

    Parameters
    ----------
    study : Study
        The study simulated.
    seed : int
        The run's seed.
    stats : BlockStats
        The merged statistics of every block
        (:class:`~tolalloc.analysis.montecarlo.BlockStats`).
    stacks : dict
        The first-order stacks, as the attribute (computed by the analysis,
        :func:`tolalloc.analysis.stacks.stacks`: a result only holds results).
    auto : bool
        Whether the run length was chosen by convergence (``samples="auto"``).
    """

    def __init__(
        self, study: Study, seed: int, stats: BlockStats, stacks: dict, auto: bool = False
    ):
        self.study, self.seed, self.auto = study, seed, auto
        self.samples = stats.n
        self.within = stats.within
        self.hist = stats.hist
        self.mean_px = stats.moments.mean
        self.std_px = stats.moments.std
        # + 0.0: a worst |error| of exactly zero is folded as -0.0 where the errors are -0.0;
        # a quantile interpolated in the maximum's bin can pass the maximum: held at it
        self.quantiles = {
            d: {
                k: min(quantile(stats.hist[i], q), stats.max[i] + 0.0) for k, q in QUANTILES.items()
            }
            | {"max": stats.max[i] + 0.0}
            for i, d in enumerate("xy")
        }
        self.stacks = {k: np.asarray(v, dtype=float) for k, v in stacks.items()}
        self.lengths = stats.lengths  # Moments per measurand (um), or None
        self.length_quantiles = None
        if stats.lengths is not None:
            h = stats.hist[2]
            self.length_quantiles = {
                k: min(quantile(h, q), stats.max[2] + 0.0) for k, q in QUANTILES.items()
            } | {"max": stats.max[2] + 0.0}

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
    def calibration(self) -> str:
        """The calibration judged: ``none``, ``affine``, ``polynomial:3``, ..."""
        cal = self.study.calibration
        return f"{cal.model}:{cal.degree}" if cal.model == "polynomial" else cal.model

    def lengths_to_dict(self) -> dict | None:
        """Per measured length: name, nominal (mm), mean, std and RSS stack of its change (um).

        With ``worst``, the quantiles of each machine's worst |change| (um), and
        ``budget_um`` (None when not set). None for a study without measurands.
        """
        if self.lengths is None:
            return None
        cal = self.study.calibration
        rss = self.stacks.get("length_rss_um", np.full(len(cal.measurands), np.nan))
        per = [
            {
                "name": m.name,
                "length_mm": m.length_mm,
                "mean_um": float(self.lengths.mean[i]),
                "std_um": float(self.lengths.std[i]),
                "rss_um": float(rss[i]),
            }
            for i, m in enumerate(cal.measurands)
        ]
        budget = self.study.budget.length_um
        worst = {k: float(v) for k, v in self.length_quantiles.items()}
        return {"measurands": per, "worst": worst, "budget_um": _finite(budget)}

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
        """Every statistic of one image direction, as ``--json`` prints it.

        Parameters
        ----------
        d : {"x", "y"}
            The image direction.

        Returns
        -------
        dict
            ``p50, p95, p99, p99_73, max`` (px), ``wc_px``, ``rss_px``,
            ``bender_px``, ``cpk`` (None where a point does not vary) and ``budget_px``.
        """
        i = "xy".index(d)
        q = self.quantiles[d]
        return {k: float(v) for k, v in q.items()} | {
            "wc_px": float(self.stacks["wc_px"][i]),
            "rss_px": float(self.stacks["rss_px"][i]),
            "bender_px": float(self.stacks["bender_px"][i]),
            "cpk": _finite(self.cpk[d]),
            "budget_px": _finite(self.budget_px[d]),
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
        } | self._calibrated_keys()

    def _calibrated_keys(self) -> dict:
        # Uncalibrated studies print exactly today's keys.
        if self.study.calibration.model == "none" and self.lengths is None:
            return {}
        return {"calibration": self.calibration, "lengths": self.lengths_to_dict()}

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

    def plot(self) -> Figure:
        """Histograms of the worst error per direction and the distortion field.

        Returns
        -------
        matplotlib.figure.Figure
            Drawn by :func:`tolalloc.report.plots.plot_simulation`.
        """
        from tolalloc.report.plots import plot_simulation

        return plot_simulation(self)
