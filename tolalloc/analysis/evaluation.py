"""Evaluating given machines: error vectors in drawing units to image errors.

Memory is bounded in the number of machines: :func:`evaluate_blocks` takes
the machines a block at a time (from a DataFrame or from :func:`iter_errors`,
which reads the errors CSV in chunks) and yields one DataFrame per block;
:func:`write_blocks` streams them out as CSV or as one JSON array.

The study's rail tables (``profile = "table"``) are applied along the travel,
on top of each machine's constant value for that source. When the study is
calibrated (any model but ``none``), every machine is also evaluated at the
calibration target: the correction is fitted to its exact errors there (no
target noise and no drift are drawn: the given errors are the machine both
when calibrated and when inspecting), and the residual is reported at the
target (what the fit leaves at its own features) and at the points, in rows
told apart by ``set``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from typing import TYPE_CHECKING, TextIO

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike

from tolalloc import arguments
from tolalloc.analysis.calibration import Correction, to_pixels
from tolalloc.analysis.points import check_points
from tolalloc.errors import ParameterError, StudyError
from tolalloc.model.profiles import RailProfiles
from tolalloc.study.csvio import check_columns, read_numeric_csv
from tolalloc.study.loader import largest

if TYPE_CHECKING:
    from tolalloc.study.loader import Study

#: Machines per block: 2048 machines at the paper's 121 points is about 14 MB of output.
BLOCK = 2048
COLUMNS = ("row", "x_mm", "y_mm", "err_x_mm", "err_y_mm", "err_x_px", "err_y_px")
#: Columns of a calibrated study: ``set`` (``target`` or ``field``) and the residual ``res_*``.
CALIBRATED_COLUMNS = COLUMNS[:1] + ("set",) + COLUMNS[1:] + (
    "res_x_mm", "res_y_mm", "res_x_px", "res_y_px",
)  # fmt: skip


def evaluate(study: Study, errors: pd.DataFrame, points: ArrayLike | None = None) -> pd.DataFrame:
    """Exact image error of each machine at each point.

    Parameters
    ----------
    study : Study
        The loaded study (:func:`tolalloc.load_study`).
    errors : DataFrame
        One row per machine, columns named by source, values in the study's
        drawing units (um, arcsec); absent columns are zero.
    points : array_like, shape (m, 2), optional
        Object points in mm; default the study's field. Checked like ``[field]``:
        below the camera and scanned within the rail's travel.

    Returns
    -------
    DataFrame
        ``row`` (machine, counted from 1), ``x_mm``, ``y_mm``, ``err_x_mm``
        (object mm along the scan), ``err_y_mm`` (image-plane mm),
        ``err_x_px``, ``err_y_px`` (:data:`COLUMNS`); ``n m`` rows, machine by
        machine. A calibrated study (:data:`CALIBRATED_COLUMNS`) gives each
        machine ``mt`` rows at the calibration target (``set = "target"``)
        then ``m`` at the points (``set = "field"``); ``err_*`` stay the raw
        errors and ``res_*`` (same units) are the errors left after the
        study's calibration: the fit's residual at the target, the calibrated
        error at the points.
    """
    if not isinstance(errors, pd.DataFrame):  # not an iterable of chunks, as below
        raise ParameterError("errors", f"expected a DataFrame, got {type(errors).__name__}")
    return pd.concat(list(evaluate_blocks(study, errors, points)), ignore_index=True)


def evaluate_blocks(
    study: Study,
    errors: pd.DataFrame | Iterable[pd.DataFrame],
    points: ArrayLike | None = None,
    block: int = BLOCK,
) -> Iterator[pd.DataFrame]:
    """:func:`evaluate`, a block of machines at a time (memory bounded in machines).

    Parameters
    ----------
    study : Study
        The loaded study.
    errors : DataFrame or iterable of DataFrame
        The machines (as in :func:`evaluate`), or chunks of them in order,
        such as :func:`iter_errors` yields.
    points : array_like, shape (m, 2), optional
        Object points in mm; default the study's field.
    block : int
        Machines per yielded block (>= 1); a chunk larger than this is split.
        A calibrated study yields as many machines as give ``block`` machines'
        rows at the points alone (its target rows come on top), at least one:
        the rows per block, and so the memory, stay those of the raw study.

    Yields
    ------
    DataFrame
        The columns of :func:`evaluate` for up to ``block`` machines, ``row``
        counting on across blocks.
    """
    arguments.study(study)
    block = arguments.positive_int("block", block)
    points = study.field_mm if points is None else check_points(study, points)
    fit = None
    if study.calibration.n_parameters > 0:
        # One fit judged at the target and the points together: one model call per block.
        fit = Correction(
            study.calibration, study.model, np.vstack([study.calibration.target_mm, points])
        )
        block = max(1, block * len(points) // len(fit.judged.points))
    if isinstance(errors, pd.DataFrame):
        chunks = [errors]
    elif isinstance(errors, Iterable) and not isinstance(errors, str | bytes | dict):
        chunks = errors
    else:
        raise ParameterError(
            "errors", f"expected a DataFrame or DataFrames, got {type(errors).__name__}"
        )
    first = 1
    for chunk in chunks:
        values = _error_values(study, chunk)
        for start in range(0, len(values), block):
            part = values[start : start + block]
            if fit is None:
                yield _block(study, part, points, first)
            else:
                yield _calibrated_block(study, fit, part, first)
            first += len(part)
    if first == 1:
        raise ParameterError("errors", "expected at least one machine (row)")


def rail_tables(study: Study, n: int) -> RailProfiles | None:
    """The study's rail tables for ``n`` machines, or None when it has none.

    Only the tables: the machines' constant rail errors stay in their error
    vectors, which the model adds (``extra``) point by point. None keeps the
    closed-form kernel, so a study without tables gives today's numbers bit for bit.

    Parameters
    ----------
    study : Study
    n : int
        Machines in the block.

    Returns
    -------
    RailProfiles or None
        Values in model units (mm, rad).
    """
    rail = study.chain.rail_joint
    out = None
    for k, name in enumerate(rail.sources):
        tol = study.tolerances.get(name)
        if tol is not None and tol.profile == "table":
            out = RailProfiles(n, rail.travel_mm) if out is None else out
            scale = study.scale[study.sources.index(name)]
            out.add_table(k, tol.table[:, 0], tol.table[:, 1] * scale)
    return out


def _block(study, values, points, first) -> pd.DataFrame:
    rail = rail_tables(study, len(values))
    ex, ey = study.model.image_error(values * study.scale, points, rail)
    px, py = study.camera.to_pixels(ex, ey)
    n, m = ex.shape
    return pd.DataFrame(
        {
            "row": np.repeat(np.arange(first, first + n), m),
            "x_mm": np.tile(points[:, 0], n),
            "y_mm": np.tile(points[:, 1], n),
            "err_x_mm": ex.ravel(),
            "err_y_mm": ey.ravel(),
            "err_x_px": px.ravel(),
            "err_y_px": py.ravel(),
        }
    )


def _calibrated_block(study, fit: Correction, values, first) -> pd.DataFrame:
    """Raw and calibrated errors of a block at the target, then at the points."""
    n, mt = len(values), len(fit.target.points)
    points = fit.judged.points
    rail = rail_tables(study, n)
    e = np.stack(study.model.image_error(values * study.scale, points, rail))  # (2, n, m)
    r = _residual(fit, e[:, :, :mt], e)
    px, rpx = to_pixels(study, e), to_pixels(study, r)
    m = len(points)
    where = pd.Categorical.from_codes(
        np.tile((np.arange(m) >= mt).astype(np.int8), n), ["target", "field"]
    )
    return pd.DataFrame(
        {
            "row": np.repeat(np.arange(first, first + n), m),
            "set": where,
            "x_mm": np.tile(points[:, 0], n),
            "y_mm": np.tile(points[:, 1], n),
            "err_x_mm": e[0].ravel(),
            "err_y_mm": e[1].ravel(),
            "err_x_px": px[0].ravel(),
            "err_y_px": px[1].ravel(),
            "res_x_mm": r[0].ravel(),
            "res_y_mm": r[1].ravel(),
            "res_x_px": rpx[0].ravel(),
            "res_y_px": rpx[1].ravel(),
        }
    )


def _residual(fit: Correction, e_target, e_judged) -> np.ndarray:
    """:meth:`Correction.residual`, each machine's numbers independent of its block.

    A BLAS product rounds a row differently with the rows around it, so the
    sums run in a fixed order, term by term, as elementwise operations (a few
    ms per block: the fit has few parameters).
    """
    n, mt = e_target.shape[1:]
    stacked = np.moveaxis(e_target, 0, 1).reshape(n, 2 * mt)
    theta = np.zeros((n, fit.solve.shape[0]))
    for k in range(2 * mt):
        theta += stacked[:, k, None] * fit.solve[:, k]
    correction = np.zeros((n, fit.apply.shape[0]))
    for j in range(fit.apply.shape[1]):
        correction += theta[:, j, None] * fit.apply[:, j]
    return e_judged - np.moveaxis(correction.reshape(n, 2, -1), 1, 0)


def _error_values(study, errors) -> np.ndarray:
    """The machines' error vectors ``(n, S)``; an unknown column is a typo, not a zero."""
    if not isinstance(errors, pd.DataFrame):
        raise ParameterError("errors", f"expected a DataFrame, got {type(errors).__name__}")
    unknown = [str(c) for c in errors.columns if c not in study.sources]
    if unknown:
        raise ParameterError("errors", f"unknown source column {unknown[0]!r}")
    try:
        values = errors.reindex(columns=study.sources, fill_value=0.0).to_numpy(dtype=float)
    except (TypeError, ValueError):
        raise ParameterError("errors", "expected numbers in every column") from None
    if not np.all(np.isfinite(values)):
        raise ParameterError("errors", "expected finite numbers (no NaN or inf)")
    _check_magnitudes(study, values)
    return values


def _check_magnitudes(study, values) -> None:
    """Errors within a study's :func:`~tolalloc.study.loader.largest` band (1 m, 45 deg):
    beyond them the exact model's numbers overflow into NaN."""
    worst = np.abs(values).max(axis=0) if len(values) else np.zeros(len(study.sources))
    for i, name in enumerate(study.sources):
        most, words = largest(study, name)
        if worst[i] > most:
            raise ParameterError("errors", f"{name}: expected at most {words}, got {worst[i]:g}")


def read_errors(study, path) -> pd.DataFrame:
    """Machines' error vectors from a CSV with columns named by source."""
    return read_numeric_csv(path, study.sources)


def iter_errors(study: Study, path, chunk: int = BLOCK) -> Iterator[pd.DataFrame]:
    """Machines' error vectors from a CSV, ``chunk`` rows at a time.

    Checked as :func:`read_errors` checks the whole file, with the same
    messages (file, data row counted from 1 over the whole file, column).

    Yields
    ------
    DataFrame
        Up to ``chunk`` machines, columns named by source, floats.

    Raises
    ------
    StudyError
        Unreadable file, unknown column, no data rows, or a cell that is not
        a finite number.
    """
    chunk = arguments.positive_int("chunk", chunk)
    path = str(path)
    allowed = list(study.sources)
    opts = dict(dtype=str, skipinitialspace=True, keep_default_na=False, chunksize=chunk)
    reader = _csv_call(path, lambda: pd.read_csv(path, **opts))
    first = 0
    with reader:
        while True:
            df = _csv_call(path, lambda: next(reader, None))
            if df is None:
                break
            check_columns(df, allowed, path, header=first == 0)
            if first:
                df.columns = [c.strip() for c in df.columns]
            yield df.apply(_numbers, args=(path, first))
            first += len(df)
    if first == 0:
        raise StudyError("no data rows", path)


def _csv_call(path, call):
    """``call()``, pandas' reading errors as the StudyError :func:`read_errors` raises."""
    try:
        return call()
    except FileNotFoundError:
        raise StudyError("file not found", path) from None
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise StudyError(f"not a readable CSV file ({exc})", path) from None


def _numbers(col: pd.Series, path: str, first: int) -> pd.Series:
    text = col.str.strip()
    values = pd.to_numeric(text, errors="coerce")
    bad = ~np.isfinite(values.to_numpy(dtype=float))
    if bad.any():
        i = int(np.argmax(bad))
        raise StudyError(
            f"row {first + i + 1}: expected a finite number, got {col.iloc[i]!r}", path, col.name
        )
    return values.astype(float)


def write_blocks(blocks: Iterable[pd.DataFrame], stream: TextIO, as_json: bool = False) -> None:
    """Write evaluated blocks as one CSV (header once) or one JSON array of records.

    Parameters
    ----------
    blocks : iterable of DataFrame
        What :func:`evaluate_blocks` yields.
    stream : text file
        Where to write (``sys.stdout``); written block by block.
    as_json : bool
        A JSON array of ``{column: value}`` records instead of CSV.
    """
    stream.write("[" if as_json else "")
    header = True
    for df in blocks:
        if as_json:
            records = df.to_dict(orient="records")
            text = ",\n".join(json.dumps(r, allow_nan=False) for r in records)
            stream.write(("\n" if header else ",\n") + text)
        else:
            df.to_csv(stream, index=False, header=header, float_format="%.9g")
        header = False
    stream.write("\n]\n" if as_json else "")


def read_points(path, study: Study | None = None) -> np.ndarray:
    """Object points ``(m, 2)`` from a CSV with columns ``x_mm``, ``y_mm``.

    With ``study``, checked as ``[field]`` is (:func:`check_points`), naming the file.
    """
    df = read_numeric_csv(path, ("x_mm", "y_mm"), required=("x_mm", "y_mm"))
    points = df[["x_mm", "y_mm"]].to_numpy()
    return points if study is None else check_points(study, points, str(path))
