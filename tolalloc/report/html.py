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
from tolalloc.report.review import BAND_YIELD, RANK_GAP, RANK_TOP, source_label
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
        _lay_out(fig)
        # No metadata block: it holds a date and Dublin Core URLs.
        no_metadata = dict.fromkeys(("Date", "Creator", "Format", "Type"))
        fig.savefig(buf, format="svg", metadata=no_metadata)
    text = buf.getvalue()
    return text[text.index("<svg") :]


def _lay_out(fig) -> None:
    """Run the figure's layout engine once and drop it, so that ``savefig`` draws once.

    With an engine set, ``savefig`` draws the whole figure twice: a dry run, in
    which the layout is solved, and the real one (a fifth of the figures' time).
    Solved here with the renderer ``savefig`` would take (the SVG one: hence
    ``savefig.format``), the positions are the same, and so are the bytes. The
    figure keeps the solved positions.
    """
    from matplotlib.layout_engine import PlaceHolderLayoutEngine

    engine = fig.get_layout_engine()
    if engine is None or isinstance(engine, PlaceHolderLayoutEngine):
        return
    with matplotlib.rc_context({"savefig.format": "svg"}):
        engine.execute(fig)
    # None would mean the rc's engine when the rc sets one: say there is none.
    with matplotlib.rc_context(
        {"figure.autolayout": False, "figure.constrained_layout.use": False}
    ):
        fig.set_layout_engine(None)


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
        figures["sweep"] = svg(plots.plot_sweep(review.sweep, b, (b, alloc.cost), alloc.status))
    if review.raw_simulation is not None:
        figures["raw_simulation"] = svg(review.raw_simulation.plot())
    if review.band_yield is not None:
        figures["band_yield"] = svg(band_yield_figure(review))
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
        "allocation_rows": allocation_rows(review),
        "changes": change_list(review),
        "capped": capped_sources(alloc),
        "has_parts": has_parts(study),
        "parts": {n: part_of(study, n) for n in study.sources},
        "label_of": lambda name: label_of(study, review.parent, name),
        "band_yield_samples": min(review.samples, BAND_YIELD["samples"]),
        "rank_gap": RANK_GAP,
        "rank_top": RANK_TOP,
        "cost_continuous": _finite(getattr(alloc, "cost_continuous", None)),
        "cost_rounded": _finite(getattr(alloc, "cost_rounded", None)),
        "diff_rows": [] if review.diff is None else review.diff.to_dict(orient="records"),
        "current_cost": current_cost(study),
        "provenance": provenance(review, date),
        "calibration": calibration_summary(study, review.calibration),
        "buys": review.calibration_buys(),
    }


def _finite(value):
    """A number to show, or None (not given, or nan: not computed)."""
    return float(value) if value is not None and np.isfinite(value) else None


def part_of(study: Study, name: str) -> dict:
    """What the drawings say of a source: ``description``, ``drawing``, ``note`` and
    ``label`` (description and drawing in one line), each "" when the study gives none."""
    tol = study.tolerances.get(name)
    out = {k: getattr(tol, k, None) or "" for k in ("description", "drawing", "note")}
    out["label"] = ", ".join(v for v in (out["description"], out["drawing"]) if v)
    return out


def label_of(study: Study, parent, name: str) -> str:
    """The description and drawing of ``name`` for tables that list more than the
    study's own sources: a source removed since the parent takes the parent's words,
    and a rail profile's term (``delta23sx sin``) those of its source."""
    for s in (study, parent):
        if s is None:
            continue
        base = max((n for n in s.sources if name.startswith(n)), key=len, default=None)
        if base is not None and base in s.tolerances:
            return part_of(s, base)["label"]
    return ""


def has_parts(study: Study) -> bool:
    """Whether any source is described or names its drawing (else no such column shows)."""
    return any(part_of(study, n)["label"] or part_of(study, n)["note"] for n in study.tolerances)


def capped_sources(alloc) -> list[str]:
    """Sources the allocation set to their general-tolerance cap, when it says so."""
    capped = getattr(alloc, "capped", None) or ()
    return sorted(c if isinstance(c, str) else c[0] for c in capped)


def allocation_rows(review: Review) -> list[dict]:
    """The allocation table's rows, with each source's description and drawing."""
    if review.allocation is None:
        return []
    capped = set(capped_sources(review.allocation))
    rows = review.allocation.to_pandas().to_dict(orient="records")
    return [
        r | part_of(review.study, r["name"]) | {"capped": r["name"] in capped}
        | _limits(review.study.tolerances[r["name"]], r["proposed_band"])
        for r in rows
    ]  # fmt: skip


def _limits(tol, proposed: float) -> dict:
    """A band's current and proposed limits as the drawing states them: ``+-t`` about
    zero, else both limits (the allocation keeps the band's centre, as the revision does)."""
    centre = 0.5 * (tol.lower + tol.upper)
    if centre == 0.0:
        return {"current_limits": f"±{tol.half_width:.6g}", "proposed_limits": f"±{proposed:.6g}"}

    def both(lo, hi):
        return f"{lo:.6g} to {hi:.6g}"

    return {
        "current_limits": both(tol.lower, tol.upper),
        "proposed_limits": both(centre - proposed, centre + proposed),
    }


def change_list(review: Review) -> list[dict]:
    """The allocation's band changes, grouped per drawing (those without one last).

    Returns
    -------
    list of dict
        ``drawing`` (``"no drawing given"`` for sources without one) and ``rows``:
        the allocation table's rows whose band changes, in the study's source order.
    """
    groups: dict[str, list] = {}
    for r in allocation_rows(review):
        if r["change"] != "same":
            groups.setdefault(r["drawing"], []).append(r)
    order = sorted(groups, key=lambda d: (d == "", d))
    return [{"drawing": d or "no drawing given", "rows": groups[d]} for d in order]


def band_yield_figure(review: Review):
    """Yield against band of the review's top sources, with each one's cost."""
    study = review.study

    def cost(name, band):
        return float(study.cost_of(name).value(band))

    labels = {n: source_label(study, n) for n in dict.fromkeys(review.band_yield.name)}
    return plots.plot_band_yield(review.band_yield, study.budget.yield_target, cost, labels)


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
        if tol.random and tol.shift:  # the mean shift the analyses draw about
            band += f", mean shift {tol.shift:+g}"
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
    t = review.sensitivity
    fig5 = dict(zip(zip(t.direction, t.name, strict=True), t.share_pct.to_numpy(), strict=True))
    shares = review.first_order_shares()
    s = review.sobol.to_pandas()
    # Plain dicts, not .loc: a DataFrame look-up costs tens of microseconds, and
    # the table makes hundreds.
    cols = (s.ST.to_numpy(), s.ST_conf.to_numpy(), s.ST_zero.to_numpy())
    sob = dict(zip(zip(s.output, s.name, strict=True), zip(*cols, strict=True), strict=True))
    rows = []
    for i, name in enumerate(review.study.sources):
        if name not in review.study.tolerances or not review.study.tolerances[name].random:
            continue
        row = {"name": name}
        for d, direction in enumerate("xy"):
            row[f"fig5_{direction}"] = fig5[(direction, name)]
            row[f"var_{direction}"] = 100 * shares[d, i]
        for out in ("x", "y", "combined"):
            st, conf, zero = sob.get((out, name), (None, None, False))
            row[f"st_{out}"], row[f"st_{out}_conf"], row[f"st_{out}_zero"] = st, conf, bool(zero)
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
