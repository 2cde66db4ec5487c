"""`evaluate` a block at a time: the same numbers whatever the block split, the
errors CSV read in chunks with the whole-file reader's messages, a streamed
JSON array, and evaluation points checked like ``[field]``."""

from __future__ import annotations

import io
import json

import numpy as np
import pandas as pd
import pytest

from tolalloc.analysis.evaluation import (
    check_points,
    evaluate,
    evaluate_blocks,
    iter_errors,
    read_errors,
    read_points,
    write_blocks,
)
from tolalloc.errors import ParameterError, StudyError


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
