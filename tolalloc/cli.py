"""The ``tolalloc`` command: a thin layer over the Python API."""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from tolalloc.errors import TolallocError
from tolalloc.study.loader import load_study

app = typer.Typer(
    help="Monte Carlo tolerance allocation for line-scan vision inspection machines.",
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    add_completion=False,
)
out = Console()
err = Console(stderr=True)

StudyArg = Annotated[Path, typer.Argument(help="Study file (TOML).", show_default=False)]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON for scripting.")]


def user_errors(fn):
    """Turn a TolallocError into one clear line on stderr and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except TolallocError as exc:
            err.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None

    return wrapper


def emit_json(obj) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, allow_nan=False) + "\n")


@app.command()
@user_errors
def sensitivity(study: StudyArg, as_json: JsonOpt = False):
    """First-order sensitivity of each source, its largest value over the field and
    its share of its group (linear or angular) per image direction (paper Fig. 5)."""
    from tolalloc.analysis.sensitivity import sensitivity_table

    s = load_study(study)
    df = sensitivity_table(s)
    if as_json:
        keys = ["name", "kind", "direction", "max_abs", "max_abs_px", "share_pct"]
        emit_json(df[keys].to_dict(orient="records"))
        return
    for direction, part in df.groupby("direction", sort=False):
        part = part[part.max_abs > 0].sort_values(["kind", "share_pct"], ascending=[False, False])
        t = Table(title=f"{s.name}: image {direction} sensitivities, max over the field")
        for col in ("source", "kind", "max |S|", "unit", "max |S| px", "px unit", "share %"):
            t.add_column(col, justify="right" if "S" in col or "%" in col else "left")
        for r in part.itertuples():
            t.add_row(
                r.name,
                r.kind,
                f"{r.max_abs:.5g}",
                r.max_abs_unit,
                f"{r.max_abs_px:.4g}",
                r.px_unit,
                f"{r.share_pct:.1f}",
            )
        out.print(t)


@app.command()
@user_errors
def evaluate(
    study: StudyArg,
    errors: Annotated[
        Path, typer.Option("--errors", help="CSV: a row per machine, columns by source.")
    ],
    points: Annotated[
        Path | None,
        typer.Option("--points", help="CSV with x_mm, y_mm (default: the study's field)."),
    ] = None,
    as_json: JsonOpt = False,
):
    """Exact image error of given machines (error vectors in drawing units)."""
    from tolalloc.analysis.evaluation import evaluate as run
    from tolalloc.analysis.evaluation import read_errors, read_points

    s = load_study(study)
    df = run(s, read_errors(s, errors), read_points(points) if points is not None else None)
    if as_json:
        emit_json(df.to_dict(orient="records"))
    else:
        df.to_csv(sys.stdout, index=False, float_format="%.9g")


def parse_samples(text: str):
    """``"auto"`` or a positive integer (``1e6`` and ``1_000_000`` accepted)."""
    if text == "auto":
        return "auto"
    try:
        value = float(text.replace("_", ""))
    except ValueError:
        value = float("nan")
    if not value.is_integer() or value <= 0:
        raise TolallocError(
            f"expected a positive whole number or 'auto', got {text!r}", key="--samples"
        )
    return int(value)


BackendOpt = Annotated[
    str, typer.Option("--backend", help="local (this machine's cores) or dask (dask.distributed).")
]
SchedulerOpt = Annotated[
    str | None,
    typer.Option("--scheduler", help="Dask scheduler address; default: a LocalCluster here."),
]


class _Backend:
    """The requested backend, closed on the way out."""

    def __init__(self, name, scheduler):
        from tolalloc.analysis.backends import get_backend

        self.backend = get_backend(name, scheduler)

    def __enter__(self):
        return self.backend

    def __exit__(self, *exc):
        self.backend.close()


SamplesOpt = Annotated[
    str, typer.Option("--samples", help="Machines to draw, or 'auto' to run until converged.")
]
SeedOpt = Annotated[int, typer.Option("--seed", help="Random seed: same seed, same numbers.")]


@app.command()
@user_errors
def simulate(
    study: StudyArg,
    samples: SamplesOpt = "10000",
    seed: SeedOpt = 0,
    backend: BackendOpt = "local",
    scheduler: SchedulerOpt = None,
    as_json: JsonOpt = False,
):
    """Monte Carlo: draw machines within their bands, report yield against the budget."""
    from tolalloc.analysis.montecarlo import simulate as run

    n = parse_samples(samples)
    s = load_study(study)
    with _Backend(backend, scheduler) as where:
        result = run(s, n, seed, show_progress=True, backend=where)
    if as_json:
        emit_json(result.to_dict())
        return
    lo, hi = result.yield_ci
    out.print(
        f"[bold]{s.name}[/]: {result.samples} machines{' (auto)' if result.auto else ''}, "
        f"seed {seed}\n"
        f"yield {100 * result.yield_:.3f} % (95 % CI {100 * lo:.3f} to {100 * hi:.3f} %), "
        f"{result.ppm_out:.0f} ppm out of budget",
        highlight=False,
    )
    t = Table(title="worst |error| over the field")
    for col in ("", escape("x [px]"), escape("y [px]")):
        t.add_column(col, justify="right")
    rows = [("budget", "budget_px"), ("p50", "p50"), ("p95", "p95"), ("p99", "p99")]
    rows += [("p99.73", "p99_73"), ("max", "max"), ("WC stack", "wc_px"), ("RSS stack", "rss_px")]
    rows += [("Bender stack", "bender_px")]
    dirs = [result.direction(d) for d in "xy"]
    for label, key in rows:
        t.add_row(label, *(f"{r[key]:.3f}" for r in dirs))
    t.add_row("Cpk (field min)", *("-" if r["cpk"] is None else f"{r['cpk']:.2f}" for r in dirs))
    out.print(t)
    out.print("WC, RSS, Bender: first-order stacks at their worst field point.", style="dim")


def parse_point(text: str | None):
    if text is None:
        return None
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise TolallocError(f"expected X_MM,Y_MM, got {text!r}", key="--point") from None
    return x, y


@app.command()
@user_errors
def sobol(
    study: StudyArg,
    samples: Annotated[int, typer.Option("--samples", help="SALib's N, a power of two.")] = 4096,
    seed: SeedOpt = 0,
    groups: Annotated[
        str, typer.Option("--groups", help="Rank each 'source' or each 'joint'.")
    ] = "source",
    second_order: Annotated[
        bool, typer.Option("--second-order", help="Also second-order indices.")
    ] = False,
    point: Annotated[
        str | None,
        typer.Option("--point", help="X_MM,Y_MM: rank the signed errors at one field point."),
    ] = None,
    backend: BackendOpt = "local",
    scheduler: SchedulerOpt = None,
    as_json: JsonOpt = False,
):
    """Sobol indices (SALib): which error sources drive the image error over their bands."""
    from tolalloc.analysis.ranking import check_power_of_two
    from tolalloc.analysis.ranking import sobol as run

    check_power_of_two(samples)
    s = load_study(study)
    with _Backend(backend, scheduler) as where:
        result = run(s, samples, seed, groups, second_order, parse_point(point), backend=where)
    if as_json:
        emit_json(result.to_dict())
        return
    df = result.to_pandas()
    out.print(
        f"[bold]{s.name}[/]: Sobol indices, N = {samples}, {result.evaluations} model runs "
        f"({result.timing['total_s']:.1f} s, {result.timing['model_s']:.1f} s in the model)",
        highlight=False,
    )
    for name in result.outputs:
        part = df[df.output == name]
        t = Table(title=f"{name}: {result.to_dict()['descriptions'][name]}")
        for col in (groups, "S1", "+-", "ST", "+- ", ""):
            t.add_column(col, justify="left" if col in (groups, "") else "right")
        for r in part.itertuples():
            note = "ST ~ 0" if r.ST_zero else ("S1 ~ 0" if r.S1_zero else "")
            t.add_row(
                r.name, f"{r.S1:.3f}", f"{r.S1_conf:.3f}", f"{r.ST:.3f}", f"{r.ST_conf:.3f}", note
            )
        out.print(t)
    out.print("~ 0: the 95 % interval covers zero (not distinguishable from zero).", style="dim")


@app.command()
@user_errors
def validate(
    study: StudyArg,
    measurements: Annotated[
        Path,
        typer.Option("--measurements", help="CSV: source, value, x_mm, y_mm, x_px and/or y_px."),
    ],
    threshold: Annotated[
        float, typer.Option("--threshold", help="Flag deviations beyond this, percent.")
    ] = 5.0,
    as_json: JsonOpt = False,
):
    """Sensitivities measured on a machine (paper eq. 19) against the model's."""
    from tolalloc.analysis.validation import read_measurements
    from tolalloc.analysis.validation import validate as run

    s = load_study(study)
    df = run(s, read_measurements(s, measurements), threshold, str(measurements))
    if as_json:
        from tolalloc.jsonable import clean, records

        worst = df.deviation_pct.abs().max()
        emit_json(
            {
                "worst_deviation_pct": clean(worst),
                "threshold_pct": threshold,
                "sensitivities": records(df),
            }
        )
        return
    t = Table(title=f"{s.name}: measured against predicted sensitivity")
    for col in (
        "source",
        "dir",
        "x_mm",
        "y_mm",
        "n",
        "measured",
        "+-",
        "predicted",
        "unit",
        "dev %",
        "",
    ):
        t.add_column(col, justify="left" if col in ("source", "dir", "unit", "") else "right")
    for r in df.itertuples():
        dev = "-" if np.isnan(r.deviation_pct) else f"{r.deviation_pct:+.2f}"
        t.add_row(
            r.source,
            r.direction,
            f"{r.x_mm:g}",
            f"{r.y_mm:g}",
            str(r.n),
            f"{r.measured:.5g}",
            f"{r.measured_se:.2g}",
            f"{r.predicted:.5g}",
            r.unit,
            dev,
            "FLAG" if r.flagged else "",
        )
    out.print(t)
    worst = df.deviation_pct.abs().max()
    out.print(
        f"worst deviation {worst:.2f} % (flag beyond {threshold:g} %; the paper's machine: 2.38 %)"
    )


def parse_sweep(text: str):
    try:
        lo, hi, n = text.split(":")
        lo, hi, n = float(lo), float(hi), int(n)
    except ValueError:
        raise TolallocError(
            f"expected LO:HI:N (px, px, count), got {text!r}", key="--sweep"
        ) from None
    if not 0 < lo < hi or n < 2:
        raise TolallocError(f"expected 0 < LO < HI and N >= 2, got {text!r}", key="--sweep")
    return lo, hi, n


@app.command()
@user_errors
def allocate(
    study: StudyArg,
    budget_x: Annotated[float | None, typer.Option("--budget-x", help="x budget, px.")] = None,
    budget_y: Annotated[float | None, typer.Option("--budget-y", help="y budget, px.")] = None,
    yield_target: Annotated[
        float | None, typer.Option("--yield", help="Target yield, 0-1.")
    ] = None,
    method: Annotated[str | None, typer.Option("--method", help="rss or wc.")] = None,
    out_file: Annotated[
        Path | None, typer.Option("--out", help="Write the next revision here.")
    ] = None,
    sweep: Annotated[
        str | None,
        typer.Option("--sweep", help="LO:HI:N: cost against budget (px, both directions)."),
    ] = None,
    samples: Annotated[
        int | None, typer.Option("--samples", help="Machines per verification.")
    ] = None,
    seed: SeedOpt = 0,
    backend: BackendOpt = "local",
    scheduler: SchedulerOpt = None,
    as_json: JsonOpt = False,
):
    """Cheapest tolerances that meet the pixel budget, verified by Monte Carlo."""
    from tolalloc.analysis import allocation as al

    _check_allocate_options(budget_x, budget_y, yield_target, method, samples, out_file)
    s = load_study(study)
    if sweep is not None:
        df = al.sweep(s, *parse_sweep(sweep), method=method)
        if as_json:
            from tolalloc.jsonable import records

            emit_json(
                {"method": df.attrs["method"], "solve_s": df.attrs["solve_s"], "sweep": records(df)}
            )
        else:
            _print_sweep(df)
        return
    with _Backend(backend, scheduler) as where:
        result = al.allocate(
            s, budget_x, budget_y, yield_target, method, samples, seed, True, backend=where
        )
    if out_file is not None:
        from tolalloc.study.revisions import write_revision

        write_revision(result, out_file)
    if as_json:
        emit_json(result.to_dict())
    else:
        _print_allocation(result, out_file)


def _check_allocate_options(budget_x, budget_y, yield_target, method, samples, out_file):
    for key, v in (("--budget-x", budget_x), ("--budget-y", budget_y)):
        if v is not None and not v > 0:
            raise TolallocError(f"expected a positive budget in px, got {v}", key=key)
    if yield_target is not None and not 0 < yield_target < 1:
        raise TolallocError(
            f"expected a fraction between 0 and 1, got {yield_target}", key="--yield"
        )
    if method is not None and method not in ("rss", "wc"):
        raise TolallocError(f"expected 'rss' or 'wc', got {method!r}", key="--method")
    if samples is not None and samples <= 0:
        raise TolallocError(
            f"expected a positive number of samples, got {samples}", key="--samples"
        )
    if out_file is not None and out_file.exists():
        raise TolallocError(
            "exists already; it is never overwritten (choose another name)", str(out_file)
        )


def _print_sweep(df):
    t = Table(title=f"cost against budget ({df.attrs['method']}, surrogate, no verification)")
    for col in ("budget [px]", "cost", "status"):
        t.add_column(escape(col), justify="right")
    for r in df.itertuples():
        t.add_row(
            f"{r.budget_px:.4g}",
            "-" if r.cost is None or r.cost != r.cost else f"{r.cost:.4g}",
            r.status,
        )
    out.print(t)
    out.print(f"{len(df)} solves in {df.attrs['solve_s']:.2f} s", style="dim")


def _print_allocation(result, out_file):
    df = result.to_pandas()
    t = Table(title=f"allocation ({result.method}): current against proposed bands")
    for col in ("source", "unit", "current +-", "proposed +-", "change", "cost now", "cost new"):
        t.add_column(col, justify="left" if col in ("source", "unit", "change") else "right")
    for r in df.itertuples():
        change = "locked" if r.locked else r.change
        t.add_row(
            r.name,
            r.unit,
            f"{r.current_band:g}",
            f"{r.proposed_band:g}",
            change,
            f"{r.cost_current:.3g}",
            f"{r.cost_proposed:.3g}",
        )
    out.print(t)
    lo, hi = result.yield_ci
    out.print(
        f"status [bold]{result.status}[/]: yield {100 * result.verified_yield:.3f} % "
        f"(95 % CI {100 * lo:.3f} to {100 * hi:.3f} %, target {100 * result.yield_target:.2f} %) "
        f"on {result.samples} machines; cost {result.cost:.4g} (was {result.cost_before:.4g}); "
        f"{len(result.attempts)} Monte Carlo verifications, surrogate budget "
        f"{result.surrogate_scale:.3g} x ({result.budget_px[0]:g}, {result.budget_px[1]:g}) px",
        highlight=False,
    )
    if result.kept_current:
        out.print(
            "The current bands already meet the budget and cost less than a re-allocation: "
            "they are kept."
        )
    if out_file is not None:
        out.print(f"wrote {out_file}")


@app.command()
@user_errors
def diff(
    old: Annotated[Path, typer.Argument(help="Earlier revision (TOML).", show_default=False)],
    new: Annotated[Path, typer.Argument(help="Later revision (TOML).", show_default=False)],
    as_json: JsonOpt = False,
):
    """What changed between two revisions of a study, source by source."""
    from tolalloc.study.revisions import diff as run

    df = run(load_study(old), load_study(new))
    if as_json:
        from tolalloc.jsonable import clean, records

        emit_json({k: clean(v) for k, v in df.attrs.items()} | {"sources": records(df)})
        return
    t = Table(
        title=f"{old} (rev {df.attrs['old_revision']}) -> {new} (rev {df.attrs['new_revision']})"
    )
    for col in ("source", "unit", "old +-", "new +-", "change", "cost change"):
        t.add_column(col, justify="left" if col in ("source", "unit", "change") else "right")
    for r in df[df.change != "same"].itertuples():
        fmt = lambda v: "-" if v is None or v != v else f"{v:g}"  # noqa: E731
        t.add_row(r.name, r.unit, fmt(r.old_band), fmt(r.new_band), r.change, fmt(r.cost_change))
    out.print(t)
    same = int((df.change == "same").sum())
    out.print(
        f"{same} sources unchanged; cost {df.attrs['old_cost']:.4g} -> {df.attrs['new_cost']:.4g}"
    )


@app.command()
@user_errors
def review(
    study: StudyArg,
    output: Annotated[
        Path | None,
        typer.Option("-o", "--output", help="Report file (default reports/<study name>.html)."),
    ] = None,
    samples: Annotated[int | None, typer.Option("--samples", help="Monte Carlo machines.")] = None,
    sobol_samples: Annotated[int | None, typer.Option("--sobol-samples", help="SALib's N.")] = None,
    seed: SeedOpt = 0,
    as_json: JsonOpt = False,
):
    """The design review: every analysis of the study in one self-contained HTML report."""
    import time

    from tolalloc.analysis.ranking import check_power_of_two
    from tolalloc.files import write_atomic
    from tolalloc.report.review import STEPS, run_review

    if samples is not None and samples <= 0:
        raise TolallocError(
            f"expected a positive number of samples, got {samples}", key="--samples"
        )
    if sobol_samples is not None:
        check_power_of_two(sobol_samples)
    t0 = time.perf_counter()
    s = load_study(study)
    path = output if output is not None else Path("reports") / f"{s.name}.html"
    with _steps(len(STEPS)) as step:
        result = run_review(s, samples, sobol_samples, seed, step)
        step("report")
        html = result.to_html()
    write_atomic(path, html, overwrite=True)
    summary = result.to_dict() | {"report": str(path), "wall_s": time.perf_counter() - t0}
    if as_json:
        emit_json(summary)
        return
    lo, hi = result.simulation.yield_ci
    out.print(
        f"[bold]{s.name}[/]: {result.verdict.upper()} the budget; yield "
        f"{100 * result.simulation.yield_:.2f} % ({100 * lo:.2f} to {100 * hi:.2f} %); "
        f"top sources {', '.join(result.top_sources())}",
        highlight=False,
    )
    out.print(f"wrote {path} ({summary['wall_s']:.1f} s)", highlight=False)


class _steps:
    """A one-line status on stderr naming the running step (terminals only)."""

    def __init__(self, total):
        self.status = None

    def __enter__(self):
        if sys.stderr.isatty():
            self.status = err.status("reviewing")
            self.status.__enter__()
        return self

    def __call__(self, name):
        if self.status is not None:
            self.status.update(f"reviewing: {name}")

    def __exit__(self, *exc):
        if self.status is not None:
            self.status.__exit__(*exc)


def main():
    app()
