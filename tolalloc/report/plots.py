"""Matplotlib figures for notebooks and the report (no pyplot state)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from matplotlib.figure import Figure

from tolalloc import arguments
from tolalloc.analysis.streaming import bin_edges
from tolalloc.errors import ParameterError

if TYPE_CHECKING:
    import pandas as pd


def _coarse_histogram(counts, top, bins=60):
    """Re-bin the fine log histogram onto ``bins`` linear bins over [0, top]."""
    edges = np.concatenate([[0.0], bin_edges()])[: len(counts) + 1]
    centres = 0.5 * (edges[:-1] + edges[1:])
    out, lin = np.histogram(centres, bins=bins, range=(0.0, top), weights=counts)
    return out, lin


def _plain_log_ticks(axis, minor: bool = True):
    """Log-axis tick labels as plain numbers (0.5, 4, 20), not 4x10^0; ``minor=False``
    drops the unlabelled minor ticks (each tick costs drawing time)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullLocator

    plain = FuncFormatter(lambda v, _: f"{v:.3g}")
    axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(plain)
    axis.set_minor_formatter(FuncFormatter(lambda v, _: ""))
    if not minor:
        axis.set_minor_locator(NullLocator())


def _round_reference(value: float) -> float:
    """A round arrow length (1, 2 or 5 times a power of ten) near ``value``."""
    if not value > 0:
        return 1.0
    power = 10.0 ** np.floor(np.log10(value))
    return float(min((1.0, 2.0, 5.0, 10.0), key=lambda m: abs(m * power - value)) * power)


def plot_simulation(result) -> Figure:
    fig = Figure(figsize=(8.5, 6.6), layout="constrained")
    axes = fig.subplots(2, 2)
    for i, d in enumerate("xy"):
        ax = axes[0, i]
        budget = result.budget_px[d]
        top = max(result.quantiles[d]["max"], budget) * 1.05
        counts, lin = _coarse_histogram(result.hist[i], top)
        ax.stairs(counts / result.samples, lin, fill=True, alpha=0.6)
        ax.axvline(budget, color="crimson", lw=2, label=f"budget {budget:g} px")
        ax.axvline(result.quantiles[d]["p99_73"], color="k", ls="--", label="99.73 %")
        ax.set_xlabel(f"worst |{d} error| over the field [px]")
        ax.set_ylabel("fraction of machines")
        ax.legend(frameon=False)
        _field_map(fig, axes[1, i], result, i, d)
    fig.suptitle(
        f"{result.study.name}: {result.samples} machines, yield {100 * result.yield_:.2f} %"
    )
    return fig


def _field_map(fig, ax, result, i, d):
    P = result.study.field_mm
    sc = ax.scatter(P[:, 0], P[:, 1], c=result.std_px[:, i], cmap="viridis", s=60, marker="s")
    if np.ptp(P[:, 0]) == 0 or np.ptp(P[:, 1]) == 0:
        # quiver scales arrows by the data's extent: a point or a line at the origin has none.
        ax.update_datalim([P.min(axis=0) - 10.0, P.max(axis=0) + 10.0])
    mean = result.mean_px[:, i]
    if np.ptp(mean) > 0 or abs(mean).max() > 0:
        arrows = ax.quiver(
            P[:, 0],
            P[:, 1],
            mean if d == "x" else 0 * mean,
            mean if d == "y" else 0 * mean,
            color="w",
            edgecolor="k",
            linewidth=0.4,
            angles="xy",
            alpha=0.9,
        )
        ref = _round_reference(np.abs(mean).max())
        # the key right of the title's line: above the axes it ran into the title
        ax.quiverkey(arrows, 1.0, 1.015, ref, f"{ref:g} px", labelpos="E", color="k",
                     coordinates="axes", fontproperties={"size": 8})  # fmt: skip
    fig.colorbar(sc, ax=ax, label=f"std of {d} error [px]", shrink=0.85, aspect=25)
    ax.set_xlabel("object x [mm]")
    ax.set_ylabel("object y [mm]")
    ax.set_aspect("equal")
    ax.set_title(f"distortion field, {d}\nspread (colour), mean (arrows)", fontsize=10, loc="left")


def plot_sobol(result, top=12) -> Figure:
    """Bars of S1 and ST with their confidence intervals, the top sources per output."""
    df = result.to_pandas()
    outputs = result.outputs
    fig = Figure(figsize=(2.9 * len(outputs), 0.3 * top + 1.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(outputs), sharex=True))
    for ax, out in zip(axes, outputs, strict=True):
        part = df[df.output == out].head(top)[::-1]
        y = np.arange(len(part))
        ax.barh(
            y + 0.2, part.ST, 0.38, xerr=part.ST_conf, label="total (ST)", color="C0", capsize=2
        )
        ax.barh(
            y - 0.2, part.S1, 0.38, xerr=part.S1_conf, label="first (S1)", color="C1", capsize=2
        )
        ax.set_yticks(y, part.name)
        ax.axvline(0, color="k", lw=0.8)
        ax.set_title(f"Sobol indices: {out}")
        ax.set_xlabel("share of variance")
    axes[0].legend(loc="lower right", frameon=False)
    return fig


def plot_shares(table) -> Figure:
    """The paper's Fig. 5: each source's max |sensitivity| as a share of its group."""
    fig = Figure(figsize=(8.5, 3.8), layout="constrained")
    axes = fig.subplots(1, 2)
    for ax, d in zip(axes, "xy", strict=True):
        part = table[(table.direction == d) & (table.share_pct > 0)]
        part = part.sort_values(["kind", "share_pct"], ascending=[False, False])
        colours = ["C0" if k == "linear" else "C3" for k in part.kind]
        ax.bar(np.arange(len(part)), part.share_pct, color=colours)
        ax.set_xticks(np.arange(len(part)), part.name, rotation=70, fontsize=8)
        ax.set_ylabel("share of group max |sensitivity| [%]")
        ax.set_title(f"image {d}: linear (blue) and angular (red) sources")
    return fig


def _check_sweep(df, budget_px, chosen):
    """:func:`plot_sweep`'s arguments, each a ParameterError naming it."""
    import pandas as pd

    need = ("budget_px", "cost", "status")
    if not isinstance(df, pd.DataFrame) or any(c not in df.columns for c in need):
        raise ParameterError(
            "df", f"expected the DataFrame tolalloc.sweep returns (columns {', '.join(need)})"
        )
    if budget_px is not None:
        arguments.positive_number("budget_px", budget_px, " of px")
    if chosen is not None:
        try:
            pair = [float(v) for v in chosen]
        except (TypeError, ValueError):
            pair = []
        if len(pair) != 2 or not all(np.isfinite(v) and v > 0 for v in pair):
            raise ParameterError("chosen", f"expected (budget_px, cost), both > 0, got {chosen!r}")


def plot_sweep(
    df: pd.DataFrame,
    budget_px: float | None = None,
    chosen: tuple[float, float] | None = None,
    status: str = "verified",
) -> Figure:
    """Cost against budget from the surrogate (a Pareto curve).

    Parameters
    ----------
    df : DataFrame
        As :func:`tolalloc.sweep` returns it: ``budget_px``, ``cost``, ``status``;
        only the ``"optimal"`` rows are drawn.
    budget_px : float, optional
        The study's budget (px), drawn as a vertical line.
    chosen : (float, float), optional
        ``(budget_px, cost)`` of the proposed allocation, drawn as a star.
    status : {"verified", "unverified"}
        The proposed allocation's status, for its label.

    Returns
    -------
    matplotlib.figure.Figure
        One axes, cost on a log scale.

    Raises
    ------
    ParameterError
        ``df`` without those columns, or a budget or point that is not finite and > 0.
    """
    _check_sweep(df, budget_px, chosen)
    arguments.choice("status", status, ("verified", "unverified"))
    fig = Figure(figsize=(6, 3.8), layout="constrained")
    ax = fig.subplots()
    ok = df[df.status == "optimal"]
    ax.plot(ok.budget_px, ok.cost, "o-", label="least cost (surrogate)")
    if budget_px is not None:
        ax.axvline(budget_px, color="crimson", lw=1.5, label=f"budget {budget_px:g} px")
    if chosen is not None:
        ax.plot([chosen[0]], [chosen[1]], "k*", ms=12, label=f"proposed ({status}, rounded)")
    ax.set_xlabel("pixel budget, x and y [px]")
    ax.set_ylabel("cost [study cost units]")
    ax.set_yscale("log")
    _plain_log_ticks(ax.yaxis)
    ax.legend(frameon=False)
    return fig


def plot_bands(df) -> Figure:
    """Proposed over current band per source (log scale): what tightens, what loosens."""
    fig = Figure(figsize=(8.5, 3.4), layout="constrained")
    ax = fig.subplots()
    ratio = df.proposed_band / df.current_band
    colours = [
        "0.6" if lk else ("C3" if r < 1 else "C2") for lk, r in zip(df.locked, ratio, strict=True)
    ]
    # From 1, not from the axis' bottom: on a log axis the biggest tightening
    # would otherwise be the shortest bar.
    ax.bar(np.arange(len(df)), ratio - 1.0, bottom=1.0, color=colours)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_yscale("log")
    _plain_log_ticks(ax.yaxis)
    ax.set_xticks(np.arange(len(df)), df.name, rotation=70, fontsize=8)
    ax.set_ylabel("proposed / current band")
    ax.set_title("red: tighten, green: may loosen, grey: locked")
    return fig


def plot_band_yield(
    df: pd.DataFrame, yield_target: float | None = None, cost=None, labels: dict | None = None
) -> Figure:
    """Yield against band, one panel per source, the band in drawing units.

    Parameters
    ----------
    df : DataFrame
        As :func:`~tolalloc.analysis.band_yield.yield_against_band` returns it:
        ``name``, ``factor``, ``band`` (half-band, drawing units), ``unit``,
        ``yield``, ``yield_low``, ``yield_high``.
    yield_target : float, optional
        The study's yield target (a fraction), drawn as a line.
    cost : callable, optional
        ``cost(name, half_band)``: that source's cost at each half-band, study
        cost units; drawn on a second (log) axis when given.
    labels : dict, optional
        Source name to the title its panel shows (default the name).

    Returns
    -------
    matplotlib.figure.Figure
        Up to two columns of panels: yield [%] (left axis) and cost (right axis)
        against the half-band on a log axis, the drawing's band dotted.
    """
    names = list(dict.fromkeys(df.name))
    cols = min(2, len(names))
    rows = -(-len(names) // cols)
    height = 2.15 * rows + 0.5
    fig = Figure(figsize=(8.5, height))
    # Fixed margins, not a layout engine: solving the layout of 2 x 4 log axes took
    # twice the time of drawing them (the review's time is budgeted).
    fig.subplots_adjust(
        left=0.08, right=0.91, top=1 - 0.3 / height, bottom=0.75 / height, wspace=0.5, hspace=0.75
    )
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, name in zip(axes, names, strict=False):
        handles = _band_yield_panel(ax, df[df.name == name], yield_target, cost)
        ax.set_title((labels or {}).get(name, name), fontsize=9)
    for ax in axes[len(names) :]:
        ax.set_visible(False)
    fig.legend(handles=handles, loc="lower center", ncols=len(handles), frameon=False, fontsize=8)
    return fig


def _band_yield_panel(ax, part, yield_target, cost) -> list:
    """One source's panel; returns the legend's handles."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    name, unit = part.name.iloc[0], part.unit.iloc[0]
    drawn = float(part.band.iloc[0] / part.factor.iloc[0])
    ax.plot(part.band, 100 * part["yield"], "o-", ms=4, color="C0")
    ax.fill_between(part.band, 100 * part.yield_low, 100 * part.yield_high, alpha=0.25, lw=0)
    handles = [
        Line2D([], [], color="C0", marker="o", ms=4, label="yield"),
        Patch(color="C0", alpha=0.25, label="95 % interval"),
    ]
    if yield_target is not None:
        ax.axhline(100 * yield_target, color="crimson", lw=1.2)
        handles.append(Line2D([], [], color="crimson", label="target"))
    ax.axvline(drawn, color="k", lw=0.8, ls=":")
    handles.append(Line2D([], [], color="k", lw=0.8, ls=":", label="band as drawn"))
    ax.set_xscale("log")
    _plain_log_ticks(ax.xaxis, minor=False)
    ax.set_xlabel(f"half-band of {name} [{unit}]", fontsize=9)
    ax.set_ylabel("yield [%]", color="C0", fontsize=9)
    if cost is not None:
        twin = ax.twinx()
        twin.plot(part.band, [cost(name, b) for b in part.band], "s--", ms=3, color="C1")
        twin.set_yscale("log")
        _plain_log_ticks(twin.yaxis, minor=False)
        twin.set_ylabel("cost [study cost units]", color="C1", fontsize=9)
        handles.append(
            Line2D([], [], color="C1", marker="s", ms=3, ls="--", label="its cost (right axis)")
        )
    return handles
