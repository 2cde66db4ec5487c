"""`evaluate` a block at a time: the same numbers whatever the block split, the
errors CSV read in chunks with the whole-file reader's messages, a streamed
JSON array, and evaluation points checked like ``[field]``.

After calibration (issue 12): a machine the model represents leaves no residual,
the residual is an independent least-squares fit to the raw errors, target and
field rows are told apart, and the study's rail tables are applied."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import tolalloc
from tolalloc.analysis.evaluation import (
    CALIBRATED_COLUMNS,
    COLUMNS,
    check_points,
    evaluate,
    evaluate_blocks,
    iter_errors,
    read_errors,
    read_points,
    write_blocks,
)
from tolalloc.errors import ParameterError, StudyError

CALIBRATED = Path(__file__).resolve().parents[1] / "studies" / "line_scan_paper_calibrated.toml"


@pytest.fixture
def machines(paper):
    rng = np.random.default_rng(5)
    names = list(paper.sources)[:6]
    return pd.DataFrame(rng.uniform(-5, 5, (23, len(names))), columns=names)


def test_blocks_match_the_model_whatever_the_split(paper, machines):
    ex, ey = paper.model.image_error(
        machines.reindex(columns=paper.sources, fill_value=0.0).to_numpy() * paper.scale,
        paper.field_mm,
    )
    for block in (1, 4, 23, 100):
        df = pd.concat(evaluate_blocks(paper, machines, block=block), ignore_index=True)
        np.testing.assert_array_equal(df.err_x_mm.to_numpy(), ex.ravel())
        np.testing.assert_array_equal(df.err_y_mm.to_numpy(), ey.ravel())
        m = len(paper.field_mm)
        np.testing.assert_array_equal(df.row.to_numpy(), np.repeat(np.arange(1, 24), m))


def test_chunked_reader_equals_the_whole_file_reader(paper, machines, tmp_path):
    path = tmp_path / "errors.csv"
    machines.to_csv(path, index=False)
    whole = read_errors(paper, path)
    chunks = list(iter_errors(paper, path, chunk=5))
    assert [len(c) for c in chunks] == [5, 5, 5, 5, 3]
    pd.testing.assert_frame_equal(pd.concat(chunks, ignore_index=True), whole)
    streamed = pd.concat(evaluate_blocks(paper, iter(chunks), block=7), ignore_index=True)
    pd.testing.assert_frame_equal(streamed, evaluate(paper, whole))


@pytest.mark.parametrize(
    "text",
    [
        "",  # empty file
        "eps56x\n",  # header only
        "eps56x,bogus\n1,2\n",  # unknown column
        "eps56x\n1\n2\n3\n4\n5\n6\nx\n",  # bad cell in a later chunk: row 7
        "eps56x\n1\n2\n3\nnan\n",
        "eps56x\n1\n2\n3\n4\n-inf\n",
        "\x00\xff\xfe garbage \x01",
    ],
)
def test_chunked_reader_gives_the_whole_file_message(paper, tmp_path, text):
    path = tmp_path / "errors.csv"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(StudyError) as whole:
        read_errors(paper, path)
    with pytest.raises(StudyError) as chunked:
        list(iter_errors(paper, path, chunk=3))
    assert str(chunked.value) == str(whole.value)


def test_missing_file(paper, tmp_path):
    with pytest.raises(StudyError, match="file not found"):
        list(iter_errors(paper, tmp_path / "nope.csv"))


def test_json_stream_is_one_array_of_the_records(paper, machines):
    buf = io.StringIO()
    write_blocks(evaluate_blocks(paper, machines, block=4), buf, as_json=True)
    records = json.loads(buf.getvalue())
    assert records == evaluate(paper, machines).to_dict(orient="records")
    buf = io.StringIO()
    write_blocks(evaluate_blocks(paper, machines, block=4), buf)
    back = pd.read_csv(io.StringIO(buf.getvalue()))
    np.testing.assert_allclose(back.to_numpy(), evaluate(paper, machines).to_numpy(), rtol=1e-8)


def test_no_machines(paper):
    with pytest.raises(ParameterError, match="at least one machine"):
        evaluate(paper, pd.DataFrame({"eps56x": []}))


def test_points_outside_the_travel_are_refused(paper, tmp_path):
    # The paper's rail travels -150..150 mm and the point at x is scanned at -x.
    inside = np.array([[0.0, 0.0], [149.0, 10.0]])
    np.testing.assert_array_equal(check_points(paper, inside), inside)
    with pytest.raises(ParameterError, match=r"point 2 \(500, 0\).*outside the travel"):
        evaluate(paper, pd.DataFrame({"eps56x": [1.0]}), [[0.0, 0.0], [500.0, 0.0]])
    path = tmp_path / "points.csv"
    path.write_text("x_mm,y_mm\n0,0\n-500,0\n")
    with pytest.raises(StudyError, match="points.csv: point 2") as exc:
        read_points(path, paper)
    assert exc.value.path == str(path)


def test_non_finite_points_are_refused(paper):
    with pytest.raises(ParameterError, match="finite x_mm, y_mm"):
        check_points(paper, [[np.nan, 0.0]])


# ---------------------------------------------------------------- after calibration


@pytest.fixture(scope="module")
def calibrated():
    return tolalloc.load_study(CALIBRATED)


@pytest.fixture
def study_text(paper_text, write_study):
    """The paper study with ``k1 = 0``, its tolerances replaced and extra tables."""

    def make(tolerances, extra=""):
        text = paper_text.split("[tolerances]")[0].replace("k1 = 8.64e-3", "k1 = 0.0")
        return tolalloc.load_study(write_study(text + extra + "\n[tolerances]\n" + tolerances))

    return make


def _random_machines(study, n, seed):
    names = [s for s in study.sources if s in study.tolerances]
    return pd.DataFrame(np.random.default_rng(seed).uniform(-5, 5, (n, len(names))), columns=names)


@pytest.mark.parametrize("model", ['"affine"', '"polynomial"\ndegree = 2'])
def test_errors_the_model_represents_leave_no_residual(study_text, model):
    # With k1 = 0 object translations move the image by an offset (x, y) and a
    # y scale (z): affine functions of the ideal image position.
    s = study_text(
        "delta34x = 10\ndelta34y = 10\ndelta34z = 10\n", f"[calibration]\nmodel = {model}\n"
    )
    machines = pd.DataFrame(
        {"delta34x": [10.0, -4.0], "delta34y": [-7.0, 3.0], "delta34z": [20.0, -9.0]}
    )
    df = evaluate(s, machines)
    assert tuple(df.columns) == CALIBRATED_COLUMNS
    for d in "xy":
        assert np.abs(df[f"err_{d}_px"]).max() > 0.1
        assert np.abs(df[f"res_{d}_px"]).max() < 1e-9
    assert set(df.set) == {"target", "field"}


def test_residual_is_an_independent_least_squares_fit(calibrated):
    """The affine fit redone with numpy.linalg.lstsq on the raw evaluate output."""
    machines = _random_machines(calibrated, 6, seed=2)
    raw = calibrated.with_calibration("none")
    T, F = calibrated.calibration.target_mm, calibrated.field_mm
    e_T = evaluate(raw, machines, T)  # the raw command's rows, at the target's points
    e_F = evaluate(raw, machines)
    n, mt, mf = len(machines), len(T), len(F)

    def design(points):  # affine in the ideal image position: x object mm, y image mm
        x, y = (c[0] for c in raw.model.image(np.zeros((1, len(raw.sources))), points))
        return np.column_stack([np.ones(len(points)), x, y])

    A, B = design(T), design(F)
    df = evaluate(calibrated, machines)
    at_target = df[df.set == "target"]
    at_field = df[df.set == "field"]
    for d in "xy":
        eT = e_T[f"err_{d}_mm"].to_numpy().reshape(n, mt)
        eF = e_F[f"err_{d}_mm"].to_numpy().reshape(n, mf)
        theta = np.linalg.lstsq(A, eT.T, rcond=None)[0]  # (3, n)
        scale = np.abs(eF).max()
        got_F = at_field[f"res_{d}_mm"].to_numpy().reshape(n, mf)
        got_T = at_target[f"res_{d}_mm"].to_numpy().reshape(n, mt)
        np.testing.assert_allclose(got_F, eF - (B @ theta).T, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(got_T, eT - (A @ theta).T, rtol=0, atol=1e-12 * scale)
        # The raw columns are the raw command's numbers, at both sets of points.
        np.testing.assert_allclose(
            at_field[f"err_{d}_mm"].to_numpy(), eF.ravel(), rtol=1e-14, atol=0
        )
        np.testing.assert_allclose(
            at_target[f"err_{d}_mm"].to_numpy(), eT.ravel(), rtol=1e-14, atol=0
        )
        # Something to remove, and the calibration removed most of it.
        assert np.abs(got_F).max() < 0.5 * scale


def test_target_and_field_rows_are_distinct(calibrated, tmp_path):
    machines = _random_machines(calibrated, 3, seed=4)
    T, F = calibrated.calibration.target_mm, calibrated.field_mm
    df = evaluate(calibrated, machines)
    mt, mf = len(T), len(F)
    assert len(df) == 3 * (mt + mf)
    for _, part in df.groupby("row"):
        assert list(part.set) == ["target"] * mt + ["field"] * mf
        np.testing.assert_array_equal(part[["x_mm", "y_mm"]].to_numpy(), np.vstack([T, F]))
    # The study's target shares no point with its field: the field's residual is not a fit's.
    field_pts = {tuple(p) for p in F}
    assert not any(tuple(p) in field_pts for p in T)
    # Given points are judged instead of the field; the target rows stay the same.
    pts = np.array([[0.0, 0.0], [50.0, -20.0]])
    given = evaluate(calibrated, machines, pts)
    assert list(given[given.row == 1].set) == ["target"] * mt + ["field"] * 2
    pd.testing.assert_frame_equal(
        given[given.set == "target"].reset_index(drop=True),
        df[df.set == "target"].reset_index(drop=True),
    )


def test_calibrated_blocks_give_the_same_bits_whatever_the_split(calibrated):
    machines = _random_machines(calibrated, 23, seed=5)
    whole = evaluate(calibrated, machines)
    for block in (1, 4, 7, 100):
        df = pd.concat(evaluate_blocks(calibrated, machines, block=block), ignore_index=True)
        pd.testing.assert_frame_equal(df, whole, check_exact=True)
    # Fewer machines a block than raw: no more rows than 40 machines at the field alone.
    rows = [len(b) for b in evaluate_blocks(calibrated, machines, block=40)]
    per = len(calibrated.calibration.target_mm) + len(calibrated.field_mm)  # 400 + 132
    assert rows == [9 * per, 9 * per, 5 * per]  # 40 x 132 / 532 = 9.9


def test_none_keeps_the_raw_columns_bit_for_bit(calibrated, paper):
    machines = _random_machines(paper, 5, seed=6)
    raw = evaluate(calibrated.with_calibration("none"), machines)
    assert tuple(raw.columns) == COLUMNS
    pd.testing.assert_frame_equal(raw, evaluate(paper, machines), check_exact=True)


def _table_study(study_text, tmp_path, values):
    q = np.linspace(-150.0, 150.0, 61)
    pd.DataFrame({"position_mm": q, "value": values(q)}).to_csv(tmp_path / "lead.csv", index=False)
    return study_text('delta23sx = { profile = "table", table = "lead.csv" }\ndelta34x = 5\n')


def test_a_constant_rail_table_is_a_constant_error(study_text, tmp_path):
    s = _table_study(study_text, tmp_path, lambda q: np.full_like(q, 3.0))
    machines = pd.DataFrame({"delta34x": [2.0, -1.0], "delta23sx": [0.0, 1.5]})
    shifted = machines.assign(delta23sx=machines.delta23sx + 3.0)
    plain = study_text("delta23sx = 5\ndelta34x = 5\n")  # no table: the closed form
    got, want = evaluate(s, machines), evaluate(plain, shifted)
    for col in ("err_x_mm", "err_y_mm"):
        np.testing.assert_allclose(got[col], want[col], rtol=1e-9, atol=1e-15)
    assert np.abs(got.err_x_mm - evaluate(plain, machines).err_x_mm).max() > 2e-3  # 3 um applied


def test_a_rail_table_applies_where_each_point_is_scanned(study_text, tmp_path):
    # A lead error growing along the travel: the point at x is scanned at q = -x,
    # so to first order it sees the table's value there, as a constant error would.
    s = _table_study(study_text, tmp_path, lambda q: 0.04 * q)  # um, 6 um at the ends
    plain = study_text("delta23sx = 5\ndelta34x = 5\n")
    got = evaluate(s, pd.DataFrame({"delta34x": [0.0]}))
    for p, row in zip(s.field_mm, got.itertuples(), strict=True):
        want = evaluate(plain, pd.DataFrame({"delta23sx": [0.04 * -p[0]]}), [p])
        assert row.err_x_mm == pytest.approx(want.err_x_mm[0], rel=1e-3, abs=1e-9)
    assert np.ptp(got.err_x_mm) > 7e-3  # it varies over the field (8 um of lead)


def test_cli_evaluates_after_the_calibration_asked_for(cli, tmp_path):
    errors = tmp_path / "errors.csv"
    errors.write_text("delta12x,eps15x\n5,3\n-2,10\n")
    paper = Path(__file__).resolve().parents[1] / "studies" / "line_scan_paper.toml"
    r = cli("evaluate", CALIBRATED, "--errors", errors)
    assert r.exit_code == 0, r.output
    df = pd.read_csv(io.StringIO(r.stdout))
    assert tuple(df.columns) == CALIBRATED_COLUMNS
    assert np.abs(df.res_x_px).max() < 1e-6 < np.abs(df.err_x_px).max()  # delta12x: an offset
    raw = cli("evaluate", CALIBRATED, "--errors", errors, "--calibration", "none", "--json")
    assert raw.exit_code == 0 and set(json.loads(raw.stdout)[0]) == set(COLUMNS)
    # The raw study takes a calibration too, fitted on its default target.
    aff = cli("evaluate", paper, "--errors", errors, "--calibration", "affine", "--json")
    recs = json.loads(aff.stdout)
    assert {r["set"] for r in recs} == {"target", "field"}
    bad = cli("evaluate", paper, "--errors", errors, "--calibration", "polynomial:1")
    assert bad.exit_code == 2 and "--calibration" in bad.output and not bad.stdout.startswith("row")
