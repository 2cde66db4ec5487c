"""The Python API refuses bad arguments with a ParameterError naming the parameter,
before any computation: the gaps an outside check of the API found (session 8)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import tolalloc
from tolalloc.errors import ParameterError, StudyError

TWO = 'eps15y = { band = 20, distribution = "uniform" }\ndelta12y = 10\n'


def raises_parameter(parameter, fn, *args, **kwargs):
    with pytest.raises(ParameterError) as info:
        fn(*args, **kwargs)
    assert info.value.parameter == parameter, info.value
    return str(info.value)


@pytest.fixture
def study(paper):
    return paper


@pytest.mark.parametrize(
    "half_widths, words",
    [
        ({"delta12x": -3}, "positive number of um for delta12x, got -3"),
        ({"delta12x": np.nan}, "got nan"),
        ({"delta12x": np.inf}, "got inf"),
        ({"delta12x": True}, "got True"),
        ({"delta12x": "5"}, "got '5'"),
        ({"eps15y": -1.0}, "of arcsec for eps15y"),
        ({"nope": 5}, "unknown source 'nope'"),
        ({3: 5}, "expected a source name, got 3"),
        ([("delta12x", 5)], "expected a dict of source name to half-width, got list"),
    ],
)
def test_bands_and_their_cost_are_checked(study, half_widths, words):
    for fn in (study.with_bands, study.cost):
        assert words in raises_parameter("half_widths", fn, half_widths)


def test_a_band_of_zero_holds_a_source_but_has_no_price(study):
    t = study.with_bands({"delta12x": 0}).tolerances["delta12x"]
    assert (t.lower, t.upper) == (0.0, 0.0)
    assert "got 0" in raises_parameter("half_widths", study.cost, {"delta12x": 0})


def test_a_band_for_a_source_without_one_is_refused(with_tolerances):
    fixed = with_tolerances(TWO + "delta56y = { value = 2.0 }\n")
    words = raises_parameter("half_widths", fixed.with_bands, {"delta56y": 5})
    assert "delta56y is a fixed value, not a band" in words
    s = with_tolerances(TWO)
    for fn in (s.with_bands, s.cost):
        assert "delta12x has no band" in raises_parameter("half_widths", fn, {"delta12x": 5})
    # what is accepted still prices and bands as before: 10 / T per source (reciprocal, B = 10)
    assert s.cost({"delta12y": 5}) == pytest.approx(10 / 20 + 10 / 5)
    assert s.cost() == pytest.approx(10 / 20 + 10 / 10)
    t = s.with_bands({"delta12y": np.float64(4.0)}).tolerances["delta12y"]
    assert (t.lower, t.upper) == (-4.0, 4.0)


@pytest.mark.parametrize("name", ["nope", "delta99x", 3, None])
def test_a_sources_unit_and_cost_need_a_source(study, name):
    raises_parameter("name", study.drawing_units, name)
    raises_parameter("name", study.cost_of, name)


@pytest.mark.parametrize(
    "model, degree, parameter, words",
    [
        ("Affine", 0, "model", "got 'Affine'"),
        (None, 0, "model", "got None"),
        (3, 0, "model", "got 3"),
        ("polynomial:2", 0, "model", "degree is its own argument"),
        ("affine", -1, "degree", "only model 'polynomial' takes a degree"),
        ("affine", 2, "degree", "only model 'polynomial'"),
        ("polynomial", True, "degree", "whole degree 2 to 8"),
        ("polynomial", 2.0, "degree", "whole degree 2 to 8"),
    ],
)
def test_with_calibration_checks_model_and_degree(study, model, degree, parameter, words):
    assert words in raises_parameter(parameter, study.with_calibration, model, degree)


def test_with_calibration_takes_a_good_model(study):
    s = study.with_calibration("polynomial", 2)
    assert (s.calibration.model, s.calibration.degree) == ("polynomial", 2)


def test_sobol_takes_a_numpy_point(with_tolerances):
    s = with_tolerances(TWO)
    a = tolalloc.sobol(s, 64, point=s.field_mm[1])
    b = tolalloc.sobol(s, 64, point=tuple(s.field_mm[1].tolist()))
    assert a.point == b.point and isinstance(a.point, tuple)
    pd.testing.assert_frame_equal(a.to_pandas(), b.to_pandas())
    assert a.to_dict() == b.to_dict()
    raises_parameter("point", tolalloc.sobol, s, 64, point=np.array([1.0, 2.0, 3.0]))
    raises_parameter("point", tolalloc.sobol, s, 64, point=np.array([1234.5, 0.0]))


def test_sobol_results_check_their_own_arguments(with_tolerances):
    r = tolalloc.sobol(with_tolerances(TWO), 64)
    for top in (0, -1, 1.5, "3", None):
        raises_parameter("top", r.plot, top)
    assert "second_order=True" in raises_parameter("second_order", r.second_order_to_pandas)


@pytest.mark.parametrize("n", [0, -1, 1.5, "3", True])
def test_review_top_sources_checks_n(n):
    from tolalloc.report.review import Review

    raises_parameter("n", Review.__new__(Review).top_sources, n)  # before any result is read


def test_plot_sweep_checks_its_arguments():
    df = pd.DataFrame({"budget_px": [1.0, 2.0], "cost": [2.0, 1.0], "status": ["optimal"] * 2})
    raises_parameter("df", tolalloc.plot_sweep, [1, 2])
    raises_parameter("df", tolalloc.plot_sweep, df.drop(columns="cost"))
    for bad in (-1.0, 0.0, np.nan, "2"):
        raises_parameter("budget_px", tolalloc.plot_sweep, df, bad)
    for bad in ((1.0,), "x", (1.0, -2.0), (np.nan, 1.0)):
        raises_parameter("chosen", tolalloc.plot_sweep, df, 1.5, bad)
    fig = tolalloc.plot_sweep(df, 1.5, (1.5, 1.2))
    assert len(fig.axes) == 1


def _measurements(x=0.0):
    return pd.DataFrame(
        {
            "source": ["eps15y"] * 2,
            "value": [-10.0, 10.0],
            "x_mm": [x, x],
            "y_mm": [0.0, 0.0],
            "x_px": [1.0, 2.0],
        }
    )


def test_validate_refuses_no_rows_and_unseen_key_points(study):
    assert "no data rows" in raises_parameter("measurements", tolalloc.validate, study,
                                              _measurements().iloc[:0])  # fmt: skip
    words = raises_parameter("measurements", tolalloc.validate, study, _measurements(10_000.0))
    assert "outside the travel [-150, 150]" in words
    assert len(tolalloc.validate(study, _measurements(50.0))) == 1


def test_validate_names_the_file_of_unseen_key_points(study, tmp_path, cli):
    path = tmp_path / "m.csv"
    _measurements(10_000.0).to_csv(path, index=False)
    result = cli("validate", study.path, "--measurements", path)
    assert result.exit_code == 2
    assert "m.csv" in result.output and "outside the travel" in result.output


def test_jacobian_px_refuses_points_the_machine_does_not_scan(study):
    words = raises_parameter("points", tolalloc.jacobian_px, study, [[1000.0, 0.0]])
    assert "rail position -1000 mm, outside the travel" in words
    assert tolalloc.jacobian_px(study, [[100.0, 0.0]]).shape == (2, 1, 36)


def test_too_many_workers_are_blamed_not_the_memory_limit(with_tolerances):
    s = with_tolerances(TWO)
    words = raises_parameter("workers", tolalloc.simulate, s, 100, workers=10**6)
    assert "1000000 blocks at once (a block per worker)" in words and "fewer workers" in words
    raises_parameter("max_memory", tolalloc.simulate, s, 100, max_memory=2**27, workers=1)


def test_a_progress_callback_must_take_two_arguments(with_tolerances):
    s = with_tolerances(TWO)
    for bad in (lambda: None, lambda done: None, lambda a, b, c: None):
        assert "2 argument(s)" in raises_parameter("progress", tolalloc.simulate, s, 16,
                                                   progress=bad)  # fmt: skip
    seen = []
    tolalloc.simulate(s, 16, progress=lambda done, planned, *rest: seen.append(done))
    assert seen


def test_sweep_reuse_must_be_a_bool(with_tolerances):
    raises_parameter("reuse", tolalloc.sweep, with_tolerances(TWO), 0.5, 1.0, 3, reuse="no")


def test_evaluate_names_what_it_was_given(study):
    words = raises_parameter("errors", tolalloc.evaluate, study, {"delta12x": [1.0]})
    assert "got dict" in words
    from tolalloc.analysis.evaluation import evaluate_blocks

    assert "got str" in raises_parameter("errors", lambda: list(evaluate_blocks(study, "e.csv")))


@pytest.mark.parametrize("path", [3, None, b"studies/line_scan_paper.toml"])
def test_load_study_wants_a_path(path):
    raises_parameter("path", tolalloc.load_study, path)


def test_load_study_still_names_a_missing_file():
    with pytest.raises(StudyError, match="cannot read"):
        tolalloc.load_study("no_such_study.toml")


def test_yield_against_band_wants_lists(study):
    from tolalloc.analysis.band_yield import yield_against_band

    assert "got 'delta12x'" in raises_parameter("sources", yield_against_band, study,
                                                sources="delta12x")  # fmt: skip
    raises_parameter("sources", yield_against_band, study, sources=[])
    raises_parameter("factors", yield_against_band, study, factors=[])
    raises_parameter("factors", yield_against_band, study, factors=2.0)


def test_write_revision_checks_its_arguments(tmp_path):
    from tolalloc.study.revisions import revision_target, write_revision

    raises_parameter("result", write_revision, None, tmp_path / "a.toml")
    raises_parameter("out", revision_target, object(), None)
