"""The HTML design-review report: one self-contained file (styles and script
inline, figures as inline SVG), rendered from a :class:`~tolalloc.report.review.Review`
with the Jinja2 templates in ``tolalloc/report/templates``."""

from __future__ import annotations

import datetime as dt
import io
import platform
from typing import TYPE_CHECKING

import cvxpy
import jinja2
import matplotlib
import numpy as np
import scipy

from tolalloc.report import plots
from tolalloc.version import __version__

if TYPE_CHECKING:
    from tolalloc.report.review import Review
    from tolalloc.study.loader import Study

_ENV = jinja2.Environment(
    loader=jinja2.PackageLoader("tolalloc.report", "templates"),
    autoescape=jinja2.select_autoescape(["html", "j2"]),
    trim_blocks=True,
    lstrip_blocks=True,
    undefined=jinja2.StrictUndefined,
)


def svg(fig) -> str:
    """A figure as an inline ``<svg>`` element, the same bytes on every run."""
    buf = io.StringIO()
    with matplotlib.rc_context({"svg.hashsalt": "tolalloc", "svg.fonttype": "path"}):
        # No metadata block: it holds a date and Dublin Core URLs.
        no_metadata = dict.fromkeys(("Date", "Creator", "Format", "Type"))
        fig.savefig(buf, format="svg", metadata=no_metadata)
    text = buf.getvalue()
    return text[text.index("<svg") :]


def fmt(value: object, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "-"
    if isinstance(value, float | np.floating):
        return f"{value:.{digits}g}"
    return str(value)


_ENV.filters["fmt"] = fmt
_ENV.filters["pct"] = lambda v, d=2: "-" if v is None else f"{100 * v:.{d}f} %"


def render(review: Review, date: dt.date | None = None) -> str:
    """The report's HTML text. ``date`` (default today) is its only varying line."""
    return _ENV.get_template("report.html.j2").render(**context(review, date))


def context(review: Review, date: dt.date | None = None) -> dict:
    study, sim = review.study, review.simulation
    figures = {
        "shares": svg(plots.plot_shares(review.sensitivity)),
        "sobol": svg(review.sobol.plot()),
        "simulation": svg(sim.plot()),
    }
    alloc = review.allocation
    if alloc is not None:
        table = alloc.to_pandas()
        figures["bands"] = svg(plots.plot_bands(table))
        b = max(study.budget.x_px, study.budget.y_px)
        figures["sweep"] = svg(plots.plot_sweep(review.sweep, b, (b, alloc.cost)))
    if review.raw_simulation is not None:
        figures["raw_simulation"] = svg(review.raw_simulation.plot())
    return {
        "review": review,
        "study": study,
        "sim": sim,
        "verdict": review.verdict,
        "figures": figures,
        "machine": machine_rows(study),
        "field": field_summary(study.field_mm),
        "tolerances": tolerance_rows(study),
        "ranking": ranking_rows(review),
        "disagreements": review.disagreements(),
        "mc_rows": [sim.direction(d) | {"direction": d} for d in "xy"],
        "allocation_rows": alloc.to_pandas().to_dict(orient="records") if alloc is not None else [],
        "diff_rows": [] if review.diff is None else review.diff.to_dict(orient="records"),
        "current_cost": current_cost(study),
        "provenance": provenance(review, date),
        "calibration": calibration_summary(study, review.calibration),
        "buys": review.calibration_buys(),
    }


def calibration_summary(study: Study, label: str) -> str:
    """One sentence: which calibration the numbers assume."""
    cal = study.calibration
    if cal.model == "none":
        return "No calibration is assumed: every number is the raw image error."
    where = "the study's target" if cal.target_given else "the field's cell centres (default)"
    noise = cal.target_noise_px
    text = (
        f"Every number assumes the {label} calibration, fitted on {len(cal.target_mm)} points of "
        f"{where}"
    )
    if np.any(noise > 0):
        text += f" located to {noise[0]:g} px (x) and {noise[1]:g} px (y), 1 sigma"
    if cal.drift:
        text += f"; drift of {', '.join(cal.drift)} is not calibrated"
    return text + ": errors are the residual after that correction."


def machine_rows(study: Study) -> list[dict]:
    rows = []
    for branch in ("object", "camera"):
        for j in getattr(study.chain, branch):
            rows.append(
                {
                    "branch": f"base -> {branch}",
                    "name": j.name,
                    "type": "prismatic (rail, along x)" if j.prismatic else "fixed",
                    "offset": ", ".join(f"{v:g}" for v in j.offset_mm),
                    "travel": "-"
                    if j.travel_mm is None
                    else f"{j.travel_mm[0]:g} to {j.travel_mm[1]:g}",
                }
            )
    return rows


def field_summary(P) -> str:
    x, y = P[:, 0], P[:, 1]
    return f"{len(P)} points, x {x.min():g} to {x.max():g} mm, y {y.min():g} to {y.max():g} mm"


def tolerance_rows(study: Study) -> list[dict]:
    rows = []
    for name in study.sources:
        tol = study.tolerances.get(name)
        if tol is None:
            continue
        band = (
            f"{tol.value:g} (fixed)"
            if tol.value is not None
            else (
                f"+-{tol.half_width:g}"
                if tol.lower == -tol.upper
                else f"{tol.lower:g} to {tol.upper:g}"
            )
        )
        cost = study.cost_of(name)
        rows.append(
            {
                "name": name,
                "band": band,
                "unit": study.drawing_units(name),
                "distribution": "-"
                if not tol.random
                else (
                    tol.distribution
                    if tol.profile in ("constant", "table")
                    else "uniform amplitude"
                ),
                "profile": tol.profile,
                "locked": "yes" if tol.locked else "",
                "cost": f"{cost.model} B={cost.B:g}"
                + (f" k={cost.k:g}" if cost.model == "sutherland" else ""),
            }
        )
    return rows


def ranking_rows(review: Review) -> list[dict]:
    """Per source: Fig. 5 shares, first-order variance shares and Sobol ST per output."""
    table = review.sensitivity.set_index(["direction", "name"])
    shares = review.first_order_shares()
    sob = review.sobol.to_pandas().set_index(["output", "name"])
    rows = []
    for i, name in enumerate(review.study.sources):
        if name not in review.study.tolerances or not review.study.tolerances[name].random:
            continue
        row = {"name": name}
        for d, direction in enumerate("xy"):
            row[f"fig5_{direction}"] = table.loc[(direction, name), "share_pct"]
            row[f"var_{direction}"] = 100 * shares[d, i]
        for out in ("x", "y", "combined"):
            key = (out, name)
            row[f"st_{out}"] = sob.loc[key, "ST"] if key in sob.index else None
            row[f"st_{out}_conf"] = sob.loc[key, "ST_conf"] if key in sob.index else None
            row[f"st_{out}_zero"] = bool(sob.loc[key, "ST_zero"]) if key in sob.index else False
        rows.append(row)
    return sorted(rows, key=lambda r: -(r["st_combined"] or 0))


def current_cost(study: Study) -> float:
    """The current bands' cost: the study's one definition (locked bands included)."""
    return study.cost()


def provenance(review: Review, date: dt.date | None) -> dict:
    study = review.study
    return {
        "tolalloc": __version__,
        "study": str(study.path),
        "sha256": study.sha256,
        "revision": study.revision,
        "seed": review.seed,
        "samples": review.simulation.samples,
        "sobol": f"N = {review.sobol_samples}, {review.sobol.evaluations} model runs (SALib)",
        "solver": f"Clarabel via cvxpy {cvxpy.__version__}",
        "software": f"Python {platform.python_version()}, numpy {np.__version__}, "
        f"scipy {scipy.__version__}, matplotlib {matplotlib.__version__}",
        "date": (date or dt.date.today()).isoformat(),
    }
