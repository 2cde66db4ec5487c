"""Matplotlib figures for notebooks and the report (no pyplot state)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from matplotlib.figure import Figure

from tolalloc.analysis.streaming import bin_edges

if TYPE_CHECKING:
    import pandas as pd


def _coarse_histogram(counts, top, bins=60):
    """Re-bin the fine log histogram onto ``bins`` linear bins over [0, top]."""
    edges = np.concatenate([[0.0], bin_edges()])[: len(counts) + 1]
    centres = 0.5 * (edges[:-1] + edges[1:])
    out, lin = np.histogram(centres, bins=bins, range=(0.0, top), weights=counts)
    return out, lin


def _plain_log_ticks(axis):
    """Log-axis tick labels as plain numbers (0.5, 4, 20), not 4x10^0."""
    from matplotlib.ticker import FuncFormatter, LogLocator

    plain = FuncFormatter(lambda v, _: f"{v:.3g}")
    axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(plain)
    axis.set_minor_formatter(FuncFormatter(lambda v, _: ""))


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
        ax.quiverkey(arrows, 0.80, 1.04, ref, f"mean {ref:g} px", labelpos="E", color="k")
    fig.colorbar(sc, ax=ax, label=f"std of {d} error [px]", shrink=0.85, aspect=25)
    ax.set_xlabel("object x [mm]")
    ax.set_ylabel("object y [mm]")
    ax.set_aspect("equal")
    ax.set_title(f"distortion field, {d}: spread (colour), mean (arrows)")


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


def plot_sweep(
    df: pd.DataFrame,
    budget_px: float | None = None,
    chosen: tuple[float, float] | None = None,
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

    Returns
    -------
    matplotlib.figure.Figure
        One axes, cost on a log scale.
    """
    fig = Figure(figsize=(6, 3.8), layout="constrained")
    ax = fig.subplots()
    ok = df[df.status == "optimal"]
    ax.plot(ok.budget_px, ok.cost, "o-", label="least cost (surrogate)")
    if budget_px is not None:
        ax.axvline(budget_px, color="crimson", lw=1.5, label=f"budget {budget_px:g} px")
    if chosen is not None:
        ax.plot([chosen[0]], [chosen[1]], "k*", ms=12, label="proposed (verified, rounded)")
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


def plot_band_yield(df, yield_target=None) -> Figure:
    """Yield against each source's band (as a factor of the drawing's), one line a source."""
    fig = Figure(figsize=(6.5, 3.8), layout="constrained")
    ax = fig.subplots()
    for name, part in df.groupby("name", sort=False):
        current = part.band.iloc[0] / part.factor.iloc[0]
        unit = part.unit.iloc[0]
        ax.plot(
            part.factor, 100 * part["yield"], "o-", ms=4, label=f"{name} (+-{current:g} {unit})"
        )
        ax.fill_between(part.factor, 100 * part.yield_low, 100 * part.yield_high, alpha=0.15, lw=0)
    if yield_target is not None:
        ax.axhline(100 * yield_target, color="crimson", lw=1.2, label="target")
    ax.axvline(1.0, color="k", lw=0.8, ls=":")
    ax.set_xscale("log")
    _plain_log_ticks(ax.xaxis)
    ax.set_xlabel("band / drawing's band (others as drawn)")
    ax.set_ylabel("yield [%]")
    ax.legend(frameon=False, fontsize=8)
    return fig
