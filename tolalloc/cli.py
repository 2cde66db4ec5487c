"""The ``tolalloc`` command: a thin layer over the Python API.

The API checks its own arguments and raises :class:`~tolalloc.errors.ParameterError`
naming the Python parameter; this layer prints it with the command's flag for that
parameter (``sobol_samples`` becomes ``--sobol-samples``), and maps every
:class:`~tolalloc.errors.TolallocError` to its exit code (:func:`~tolalloc.errors.exit_code`:
2 for bad input, 3 for a numerical failure), one line on stderr, no traceback.
"""

from __future__ import annotations

import functools
import inspect
import json
import os
import sys
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich import box
from rich.console import Console
from rich.markup import escape
from rich.measure import Measurement
from rich.segment import Segments
from rich.table import Table

from tolalloc.errors import ParameterError, TolallocError, exit_code
from tolalloc.study.loader import load_study
from tolalloc.version import __version__

app = typer.Typer(
    help="Monte Carlo tolerance allocation for line-scan vision inspection machines.",
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    add_completion=False,
)


class WholeConsole(Console):
    """A console that never cuts a table's cells and never wraps redirected output.

    rich fits a table that is wider than the console by shrinking its columns and
    ending cut cells with "…": a source name or a number cut so reads as another
    one. Here each column is kept as wide as its widest cell (a header may wrap
    between words); a table that does not fit so drops its frame, and one that
    still does not fit is printed at its own width: the terminal folds its lines,
    every cell stays whole. Output that is not a terminal (a file, a pipe) is
    never wrapped: a table there takes its natural width, and text lines run on.
    """

    def print(self, *objects, **kwargs):
        if not self.is_terminal:
            kwargs.setdefault("soft_wrap", True)
        if len(objects) == 1 and isinstance(objects[0], Table):
            return self._print_table(objects[0], **kwargs)
        return super().print(*objects, **kwargs)

    def _print_table(self, table: Table, **kwargs):
        wide = self.options.update_width(10**6)
        natural = Measurement.get(self, wide, table).maximum
        if natural <= self.width:
            return super().print(table, **kwargs)
        width = self._fit(table, wide) if self.is_terminal else natural
        lines = list(self.render(table, self.options.update_width(width)))
        kwargs.update(crop=False, soft_wrap=True, end="")
        return super().print(Segments(lines), **kwargs)

    def _fit(self, table: Table, wide) -> int:
        """Fix each column's width to fit the terminal if it can; the table's width.

        rich's own fitting shrinks columns below their widest cell, so it is not
        used: each column gets its widest cell (its header may wrap between
        words), then what the terminal has left goes to the headers that wrap,
        the nearest to fitting first.
        """

        def content(cell):
            cell = self.render_str(cell) if isinstance(cell, str) else cell
            return Measurement.get(self, wide, cell)

        ranges = []
        for column in table.columns:
            whole = max((content(c).maximum for c in column.cells), default=0)
            header = content(column.header)
            ranges.append((max(whole, header.minimum), max(whole, header.maximum)))
            column.width = ranges[-1][0]
        total = Measurement.get(self, wide, table).maximum
        if total > self.width:  # no frame, one space between columns: n + 1 columns fewer
            table.box, table.show_edge = box.SIMPLE_HEAD, False
            table.pad_edge, table.collapse_padding = False, True
            total = Measurement.get(self, wide, table).maximum
        spare = self.width - total
        for i in sorted(range(len(ranges)), key=lambda i: ranges[i][1] - ranges[i][0]):
            give = max(0, min(spare, ranges[i][1] - ranges[i][0]))
            table.columns[i].width += give
            spare -= give
        return max(self.width, total)


out = WholeConsole(emoji=False)  # ":b:" in a message is text, not an emoji
err = WholeConsole(stderr=True, emoji=False)

StudyArg = Annotated[Path, typer.Argument(help="Study file (TOML).", show_default=False)]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON for scripting.")]
CalibrationOpt = Annotated[
    str | None,
    typer.Option(
        "--calibration",
        help="Calibration model instead of the study's: none, offset, rigid, similarity, "
        "affine or polynomial:DEGREE.",
        show_default=False,
    ),
]

MaxMemoryOpt = Annotated[
    str | None,
    typer.Option(
        "--max-memory",
        help="Memory limit, e.g. 2G or 512M: large fields are computed a run of points at a "
        "time to stay within it; what cannot be is refused. Default: a quarter of this "
        "machine's memory.",
        show_default=False,
    ),
]


#: API parameters whose command-line option has another name.
API_TO_OPTION = {
    "threshold_pct": "threshold",
    "name": "backend",
    "out": "out_file",
    "low": "sweep",
    "high": "sweep",
    "n": "sweep",
    "workers": "max_memory",  # the command runs a block per core: its limit is the knob
}
#: Exit code of an error that is not the user's: a bug, reported in one line.
INTERNAL_ERROR = 1
#: The shell's code for a process whose reader closed the pipe (128 + SIGPIPE).
BROKEN_PIPE = 141


def options(command) -> dict[str, str]:
    """Each parameter of a command function, and its long option (``--sobol-samples``).

    Read from the ``typer.Option`` declarations in the signature, so that the
    message names exactly the flag the user typed.
    """
    flags = {}
    for name, param in inspect.signature(command, eval_str=True).parameters.items():
        meta = getattr(param.annotation, "__metadata__", ())
        info = next((m for m in meta if isinstance(m, typer.models.OptionInfo)), None)
        if info is None:
            continue
        decls = [d for d in (info.default, *info.param_decls) if isinstance(d, str)]
        decls = [d for d in decls if d.startswith("--")]
        if decls:  # every option here names its flag
            flags[name] = max(decls, key=len)
    return flags


def message_for(exc: TolallocError, command=None) -> str:
    """The error's one line, its parameter named by the command's flag where it has one."""
    if isinstance(exc, ParameterError) and command is not None:
        flag = options(command).get(API_TO_OPTION.get(exc.parameter, exc.parameter))
        if flag is not None:
            return f"{flag}: {exc.detail}"
    return str(exc)


def user_errors(fn):
    """A TolallocError becomes one line on stderr and its exit code; no traceback.

    Anything else is a bug: one line asking for a report, exit code 1
    (``TOLALLOC_TRACEBACK=1`` shows the traceback).
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except TolallocError as exc:
            text = message_for(exc, fn)
            err.print(f"[bold red]error:[/] {escape(text)}", highlight=False, soft_wrap=True)
            raise typer.Exit(exit_code(exc)) from None
        except (typer.Exit, typer.Abort, KeyboardInterrupt):
            raise
        except BrokenPipeError:
            # The reader (`| head`) has gone: not an error of ours. Point stdout at
            # /dev/null so that Python's flush at exit does not raise again.
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            raise typer.Exit(BROKEN_PIPE) from None
        except Exception as exc:
            if os.environ.get("TOLALLOC_TRACEBACK"):
                raise
            text = f"internal error (please report it): {type(exc).__name__}: {exc}"
            err.print(f"[bold red]error:[/] {escape(text)}", highlight=False, soft_wrap=True)
            raise typer.Exit(INTERNAL_ERROR) from None

    return wrapper


def _version(value: bool):
    if value:
        out.print(f"tolalloc {__version__}", highlight=False)
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
):
    """Monte Carlo tolerance allocation for line-scan vision inspection machines."""


def parse_calibration(text: str) -> tuple[str, int]:
    """``MODEL`` or ``polynomial:DEGREE`` as ``(model, degree)``."""
    from tolalloc.study.calibration import MAX_DEGREE, MODELS

    model, sep, degree = text.partition(":")
    if model not in MODELS:
        raise ParameterError(
            "calibration", f"expected one of {', '.join(MODELS)} (polynomial:DEGREE), got {text!r}"
        )
    if model != "polynomial":
        if sep:
            raise ParameterError("calibration", f"only polynomial takes a degree, got {text!r}")
        return model, 0
    if not degree.isdigit() or not 2 <= int(degree) <= MAX_DEGREE:
        raise ParameterError(
            "calibration",
            f"expected polynomial:DEGREE with a whole DEGREE 2 to {MAX_DEGREE}, got {text!r}",
        )
    return model, int(degree)


def load(study: Path, calibration: str | None = None):
    """The study, fitting ``--calibration``'s model instead of its own when given."""
    from tolalloc.errors import StudyError

    if calibration is not None:
        model, degree = parse_calibration(calibration)  # before reading the file
    s = load_study(study)
    if calibration is None:
        return s
    try:
        return s.with_calibration(model, degree)
    except StudyError as exc:
        raise ParameterError("calibration", f"{calibration}: {exc.detail}") from None


def _finite(record: dict) -> dict:
    """``record`` with NaN as None (JSON has no NaN): a share with no raw to take it of."""
    return {k: None if isinstance(v, float) and np.isnan(v) else v for k, v in record.items()}


def emit_json(obj) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, allow_nan=False) + "\n")


@app.command()
@user_errors
def sensitivity(
    study: StudyArg,
    as_json: JsonOpt = False,
    calibration: CalibrationOpt = None,
    max_memory: MaxMemoryOpt = None,
):
    """First-order sensitivity of each source, its largest value over the field and
    its share of its group (linear or angular) per image direction (paper Fig. 5)."""
    from tolalloc import arguments
    from tolalloc.analysis.sensitivity import (
        calibration_table,
        removed_by_source,
        sensitivity_table,
    )

    limit = arguments.memory("max_memory", max_memory)  # checked before the study is read
    memory = {} if max_memory is None else {"max_memory": limit}  # else the API's default
    s = load(study, calibration)
    calibrated = s.calibration.model != "none"
    if calibrated:  # a field too large for the calibrated table: refused before the raw one
        from tolalloc.analysis.stacks import calibrated_runs

        calibrated_runs(s, limit)
    df = sensitivity_table(s, **memory)
    if calibrated:  # a raw study prints exactly today's records
        terms = calibration_table(s, **memory)
        per_source = removed_by_source(terms)
    removed_keys = ["raw_max_px", "calibrated_max_px", "removed_pct"]
    if as_json:
        keys = ["name", "kind", "direction", "max_abs", "max_abs_px", "share_pct"]
        records = df[keys].to_dict(orient="records")
        for rec in records if calibrated else ():
            key = (rec["name"], rec["direction"])
            if key not in per_source.index:  # no band: the calibration's columns leave it out
                rec.update(dict.fromkeys(removed_keys), terms=[])
                continue
            rec.update(_finite(per_source.loc[key, removed_keys].to_dict()))
            mine = terms[(terms.source == rec["name"]) & (terms.direction == rec["direction"])]
            mine = mine[mine.term != ""]
            rec["terms"] = [_finite(t) for t in mine[["term", *removed_keys]].to_dict("records")]
        emit_json(records)
        return
    for direction, part in df.groupby("direction", sort=False):
        shown = part.max_abs > 0
        if calibrated:  # and what a fit that couples the directions adds where there was none
            pct = [per_source.removed_pct.get((n, direction), 0.0) for n in part.name]
            shown |= np.isnan(np.array(pct, dtype=float))  # removed_pct's "added"
        part = part[shown].sort_values(["kind", "share_pct"], ascending=[False, False])
        t = Table(title=f"{s.name}: image {direction} sensitivities, max over the field")
        cols = ["source", "kind", "max |S|", "unit", "max |S| px", "px unit", "share %"]
        cols += ["removed %"] if calibrated else []
        for col in cols:
            t.add_column(col, justify="right" if "S" in col or "%" in col else "left")
        for r in part.itertuples():
            key = (r.name, direction)
            extra = []
            if calibrated:
                banded = key in per_source.index
                pct = per_source.loc[key, "removed_pct"] if banded else None
                extra = ["-" if pct is None else ("added" if np.isnan(pct) else f"{pct:.1f}")]
            t.add_row(
                r.name,
                r.kind,
                f"{r.max_abs:.5g}",
                r.max_abs_unit,
                f"{r.max_abs_px:.4g}",
                r.px_unit,
                f"{r.share_pct:.1f}",
                *extra,
            )
        out.print(t)
    if calibrated:
        out.print(
            f"removed %: share of the largest sensitivity the {s.calibration.model} calibration "
            "removes (a rail profile: its largest term; negative: calibration adds error; "
            "added: it adds error where the source had none; -: a source without a band).",
            style="dim",
        )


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
    calibration: CalibrationOpt = None,
    max_memory: MaxMemoryOpt = None,
):
    """Exact image error of given machines (error vectors in drawing units, the study's
    rail tables applied). A calibrated study adds rows at its target (set = target) and
    the error left after calibration (res_*): the fit's residual at the target, the
    calibrated error at the points (set = field)."""
    from tolalloc import arguments
    from tolalloc.analysis.evaluation import evaluate_blocks, iter_errors, read_points, write_blocks
    from tolalloc.analysis.streaming import evaluate_block

    limit = arguments.memory("max_memory", max_memory)
    s = load(study, calibration)
    pts = read_points(points, s) if points is not None else None
    m = len(s.field_mm if pts is None else pts)
    block = evaluate_block(m, limit, as_json)  # machines a block; one too many is refused
    # One checking pass first, so that a bad cell deep in the file writes nothing;
    # then block by block: memory stays bounded however many machines.
    for _ in iter_errors(s, errors):
        pass
    blocks = evaluate_blocks(s, iter_errors(s, errors), pts, block)
    write_blocks(blocks, sys.stdout, as_json=as_json)


def parse_samples(text: str):
    """``"auto"`` or a positive integer (``1e6`` and ``1_000_000`` accepted)."""
    if text == "auto":
        return "auto"
    try:
        value = float(text.replace("_", ""))
    except ValueError:
        value = float("nan")
    if not value.is_integer() or value <= 0:
        raise ParameterError("samples", f"expected a positive whole number or 'auto', got {text!r}")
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
    calibration: CalibrationOpt = None,
    max_memory: MaxMemoryOpt = None,
):
    """Monte Carlo: draw machines within their bands, report yield against the budget."""
    from tolalloc import arguments
    from tolalloc.analysis.montecarlo import points_per_block
    from tolalloc.analysis.montecarlo import simulate as run
    from tolalloc.progress import Bar

    n = parse_samples(samples)
    limit = arguments.memory("max_memory", max_memory)
    s = load(study, calibration)
    points_per_block(s, limit, os.cpu_count() or 1)  # refused before a cluster starts
    with _Backend(backend, scheduler) as where, Bar("simulating") as bar:
        result = run(s, n, seed, progress=bar, backend=where, max_memory=limit)
    if as_json:
        emit_json(result.to_dict())
        return
    lo, hi = result.yield_ci
    out.print(
        f"[bold]{s.name}[/]: {result.samples} machines{' (auto)' if result.auto else ''}, "
        f"seed {seed}\n"
        f"yield {100 * result.yield_:.3f} % (95 % CI {100 * lo:.3f} to {100 * hi:.3f} %), "
        f"{result.ppm_out:.0f} ppm out of budget"
        + ("" if s.calibration.model == "none" else f"\nafter calibration: {result.calibration}"),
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
        t.add_row(label, *("-" if r[key] is None else f"{r[key]:.3f}" for r in dirs))
    t.add_row("Cpk (field min)", *("-" if r["cpk"] is None else f"{r['cpk']:.2f}" for r in dirs))
    out.print(t)
    out.print("WC, RSS, Bender: first-order stacks at their worst field point.", style="dim")
    _print_lengths(result.lengths_to_dict())


def _print_lengths(lengths: dict | None) -> None:
    if lengths is None:
        return
    t = Table(title="change of the measured lengths after calibration")
    for col in ("length", "nominal [mm]", "mean [um]", "std [um]", "RSS stack [um]"):
        t.add_column(escape(col), justify="left" if col == "length" else "right")
    for m in lengths["measurands"]:
        t.add_row(
            m["name"],
            f"{m['length_mm']:.2f}",
            *(f"{m[k]:.3f}" for k in ("mean_um", "std_um", "rss_um")),
        )
    out.print(t)
    w, budget = lengths["worst"], lengths["budget_um"]
    out.print(
        f"worst |change| per machine: p99.73 {w['p99_73']:.3f} um, max {w['max']:.3f} um"
        + ("" if budget is None else f" (budget {budget:g} um)"),
        highlight=False,
    )


def parse_point(text: str | None):
    if text is None:
        return None
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise ParameterError("point", f"expected X_MM,Y_MM, got {text!r}") from None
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
    calibration: CalibrationOpt = None,
    max_memory: MaxMemoryOpt = None,
):
    """Sobol indices (SALib): which error sources drive the image error over their bands."""
    from tolalloc import arguments
    from tolalloc.analysis.backends import LocalBackend
    from tolalloc.analysis.montecarlo import concurrent_blocks
    from tolalloc.analysis.ranking import check_power_of_two, check_sobol
    from tolalloc.analysis.ranking import sobol as run

    check_power_of_two(samples, "samples")  # before reading the study
    limit = arguments.memory("max_memory", max_memory)
    s = load(study, calibration)
    # blocks at once, as the run will take them (checked before a cluster is started)
    blocks = 1 if backend == "dask" else concurrent_blocks(LocalBackend())
    check_sobol(s, samples, groups, second_order, parse_point(point), limit, blocks)
    with _Backend(backend, scheduler) as where:
        result = run(
            s, samples, seed, groups, second_order, parse_point(point), backend=where,
            max_memory=limit,
        )  # fmt: skip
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
    for name in result.constant:
        out.print(f"{name}: does not vary over the bands; not ranked.")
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
        raise ParameterError("sweep", f"expected LO:HI:N (px, px, count), got {text!r}") from None
    if not 0 < lo < hi or n < 2:
        raise ParameterError("sweep", f"expected 0 < LO < HI and N >= 2, got {text!r}")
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
        str | None,
        typer.Option(
            "--out",
            help="Write the next revision to this file, or into this folder when it ends "
            "in / (as <name>_rev<R>.toml); R is the next revision no sibling uses.",
        ),
    ] = None,
    sweep: Annotated[
        str | None,
        typer.Option("--sweep", help="LO:HI:N: cost against budget (px, both directions)."),
    ] = None,
    samples: Annotated[
        int | None, typer.Option("--samples", help="Least maximum machines of a verification run.")
    ] = None,
    seed: SeedOpt = 0,
    backend: BackendOpt = "local",
    scheduler: SchedulerOpt = None,
    as_json: JsonOpt = False,
    calibration: CalibrationOpt = None,
):
    """Cheapest tolerances that meet the pixel budget, verified by Monte Carlo."""
    from tolalloc.analysis import allocation as al
    from tolalloc.analysis.stacks import check_surrogate_size

    if sweep is not None:  # the surrogate alone: options of a verified allocation would be lost
        given = {
            "--out": out_file, "--budget-x": budget_x, "--budget-y": budget_y,
            "--yield": yield_target, "--samples": samples, "--scheduler": scheduler,
        }  # fmt: skip
        ignored = [flag for flag, value in given.items() if value is not None]
        if ignored:
            raise ParameterError(
                "sweep",
                f"cost against budget comes from the surrogate alone, which takes no "
                f"{', '.join(ignored)}; run allocate without --sweep for a verified revision",
            )
    s = load(study, calibration)
    check_surrogate_size(s)  # a field too large for the surrogate, before any work
    if out_file is not None and sweep is None:
        # Before the long run: the revision's name and file, and that nothing is overwritten.
        from tolalloc.study.revisions import revision_target

        revision_target(s, out_file)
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
    from tolalloc.progress import Bar

    with _Backend(backend, scheduler) as where, Bar("verifying") as bar:
        result = al.allocate(
            s, budget_x, budget_y, yield_target, method, samples, seed, bar, backend=where
        )
    written = None
    if out_file is not None:  # chosen again: a sibling written meanwhile keeps its name
        from tolalloc.study.revisions import write_revision

        written = write_revision(result, out_file)
    if as_json:
        emit_json(result.to_dict() | ({"out": str(written)} if written is not None else {}))
    else:
        _print_allocation(result, written)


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
    lo, hi = result.verdict_ci
    out.print(
        f"status [bold]{result.status}[/]: yield {100 * result.verified_yield:.3f} % "
        f"(verdict's 95 % interval {100 * lo:.3f} to {100 * hi:.3f} %, "
        f"target {100 * result.yield_target:.2f} %) on {result.verified_samples} machines; "
        f"cost {result.cost:.4g} (was {result.cost_before:.4g}); "
        f"{len(result.attempts)} Monte Carlo verifications, surrogate budget "
        f"{result.surrogate_scale:.3g} x ({result.budget_px[0]:g}, {result.budget_px[1]:g}) px",
        highlight=False,
    )
    rise = result.cost_rounded / result.cost_continuous - 1.0
    out.print(
        f"cost of the surrogate optimum {result.cost_continuous:.4g} continuous, "
        f"{result.cost_rounded:.4g} rounded to the drawing steps ({100 * rise:+.1f} %)",
        highlight=False,
    )
    if result.capped:
        out.print(
            "no sensitivity anywhere in the field, so allocated at the loosest band allowed "
            "(its cap): "
            + ", ".join(
                f"{n} {result.tolerances[n]:g} {result.parent.drawing_units(n)}"
                + ("" if result.tolerances[n] == cap else f" (cap {cap:g})")
                for n, cap in ((n, result.bounds[n][1]) for n in result.capped)
            ),
            highlight=False,
        )
    if result.kept_current:
        out.print(
            "The current bands meet the budget, lie on the drawing steps within their bounds, "
            "and a re-allocation would cost no less: they are kept unchanged."
        )
    if out_file is not None:
        out.print(f"wrote {escape(str(out_file))}", highlight=False)


@app.command()
@user_errors
def diff(
    old: Annotated[Path, typer.Argument(help="Earlier revision (TOML).", show_default=False)],
    new: Annotated[Path, typer.Argument(help="Later revision (TOML).", show_default=False)],
    as_json: JsonOpt = False,
):
    """What changed between two revisions of a study, source by source: bands, centres,
    distributions, locks, bounds and cost models; sources added or removed."""
    from tolalloc.study.revisions import diff as run

    df = run(load_study(old), load_study(new))  # warns when NEW's parent OLD has changed
    if as_json:
        from tolalloc.jsonable import clean, records

        attrs = {k: v if k == "counts" else clean(v) for k, v in df.attrs.items()}
        emit_json(attrs | {"sources": records(df)})
        return
    t = Table(
        title=f"{old} (rev {df.attrs['old_revision']}) -> {new} (rev {df.attrs['new_revision']})"
    )
    for col in ("source", "unit", "old +-", "new +-", "change", "also changed", "cost change"):
        left = col in ("source", "unit", "change", "also changed")
        t.add_column(col, justify="left" if left else "right")
    fmt = lambda v: "-" if v is None else f"{v:g}"  # noqa: E731
    for r in df[df.change != "same"].itertuples():
        t.add_row(
            r.name,
            r.unit,
            fmt(r.old_band),
            fmt(r.new_band),
            r.change,
            r.details or "",
            f"{r.cost_change:+.4g}",
        )
    out.print(t)
    counts = df.attrs["counts"]
    order = ("added", "removed", "tighter", "looser", "changed")
    said = [f"{counts[k]} {k}" for k in order if counts.get(k)]
    said.append(f"{counts.get('same', 0)} unchanged")
    a, b = df.attrs["old_cost"], df.attrs["new_cost"]
    out.print(f"{', '.join(said)}; cost {a:.4g} -> {b:.4g} ({b - a:+.4g})", highlight=False)


@app.command()
@user_errors
def review(
    study: StudyArg,
    output: Annotated[
        Path | None,
        typer.Option(
            "-o",
            "--output",
            help="Report file (default reports/<study name>.html); an existing file is "
            "replaced only if it is an earlier report.",
        ),
    ] = None,
    samples: Annotated[int | None, typer.Option("--samples", help="Monte Carlo machines.")] = None,
    sobol_samples: Annotated[int | None, typer.Option("--sobol-samples", help="SALib's N.")] = None,
    seed: SeedOpt = 0,
    as_json: JsonOpt = False,
    calibration: CalibrationOpt = None,
):
    """The design review: every analysis of the study in one self-contained HTML report."""
    import time

    from tolalloc.files import REPORT_MARKS, check_output_path, snapshot, write_output
    from tolalloc.progress import Steps
    from tolalloc.report.review import run_review

    t0 = time.perf_counter()
    s = load(study, calibration)
    path = output if output is not None else Path("reports") / f"{s.name}.html"
    check_output_path(path, True, "output", REPORT_MARKS)  # before the long run
    before = snapshot(path)  # to tell, at the end, whether another run replaced it meanwhile
    with Steps("reviewing") as step:
        result = run_review(s, samples, sobol_samples, seed, step)
        step("report")
        html = result.to_html()
    written = write_output(path, html, overwrite=True, previous=before, marks=REPORT_MARKS)
    summary = result.to_dict() | {
        "report": str(path),
        "replaced_other_run": written.replaced_other_run,
        "wall_s": time.perf_counter() - t0,
    }
    if written.replaced_other_run:
        print(
            f"warning: {path} was written by another run while this one ran; "
            "this run's report replaced it",
            file=sys.stderr,
        )
    if as_json:
        emit_json(summary)
        return
    lo, hi = result.simulation.yield_ci
    out.print(
        f"[bold]{s.name}[/]: {_VERDICTS[result.verdict]}; yield "
        f"{100 * result.simulation.yield_:.2f} % ({100 * lo:.2f} to {100 * hi:.2f} %); "
        f"top sources {', '.join(result.top_sources())}",
        highlight=False,
    )
    out.print(f"wrote {escape(str(path))} ({summary['wall_s']:.1f} s)", highlight=False)


#: The review's verdict as its status line says it.
_VERDICTS = {
    "meets": "MEETS the budget",
    "misses": "MISSES the budget",
    "marginal": "MARGINAL: the yield's interval straddles the target",
}


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    # A study's warning is for the engineer, not a programmer: no source line.
    print(f"warning: {message}", file=sys.stderr if file is None else file)


def main() -> None:
    """The console script ``tolalloc``."""
    import warnings

    warnings.showwarning = _one_line_warning
    try:
        app()
    except SystemExit as exc:
        _end(exc.code)
    _end(0)


def _end(code) -> None:
    """End the process once its work is done, without tearing the interpreter down.

    Python's finalization frees every module's objects one by one: with numba's
    kernels and cvxpy loaded that took half a second after a review had written its
    report (measured on the paper study). Exit handlers still run and the standard
    streams are flushed first; a message as the code goes to stderr, as ``sys.exit``.
    """
    import atexit

    if isinstance(code, str):
        print(code, file=sys.stderr)
        code = 1
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more to say
            pass
    os._exit(0 if code is None else int(code))
