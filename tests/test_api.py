"""The public API: discoverable (``__all__``, ``dir``), exports every result class
and exception, checks its own arguments (ParameterError naming the Python
parameter), and the CLI names the flag and exits with the error's code."""

from __future__ import annotations

import ast
import importlib
import inspect
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import tolalloc
from tolalloc import errors
from tolalloc.analysis.backends import LocalBackend, get_backend
from tolalloc.errors import (
    InfeasibleBudget,
    NumericalError,
    ParameterError,
    StudyError,
    TolallocError,
)

ROOT = Path(__file__).resolve().parents[1]
SUBPACKAGES = ("model", "study", "analysis", "report")


# -- discoverable ----------------------------------------------------------------------


def test_dir_lists_the_lazy_names_and_all_resolves():
    listed = dir(tolalloc)
    for name in tolalloc.__all__:
        assert name in listed, name
        assert getattr(tolalloc, name) is not None
    for name in ("simulate", "sobol", "run_review", "allocate", "sweep", "plot_sweep"):
        assert name in listed and callable(getattr(tolalloc, name))
    with pytest.raises(AttributeError, match="no attribute 'simulat'"):
        tolalloc.simulat  # noqa: B018


@pytest.mark.parametrize("name", SUBPACKAGES)
def test_subpackages_are_discoverable_too(name):
    package = importlib.import_module(f"tolalloc.{name}")
    for attr in package.__all__:
        assert attr in dir(package)
        obj = getattr(package, attr)
        # The same object as at the top level, where both export it.
        if attr in tolalloc.__all__:
            assert getattr(tolalloc, attr) is obj, attr


def test_the_lazy_names_are_functions_and_classes_not_modules():
    """A submodule named like a function would replace it once imported."""
    import tolalloc.analysis.allocation  # noqa: F401  (imports every allocation module)
    import tolalloc.report.review  # noqa: F401

    for name in tolalloc.__all__:
        assert not inspect.ismodule(getattr(tolalloc, name)), name


def _classes_in_package(suffix):
    found = set()
    for path in (ROOT / "tolalloc").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and node.name.endswith(suffix):
                found.add(node.name)
    return found


def test_every_result_class_is_exported():
    results = _classes_in_package("Result")
    assert {"SimulationResult", "SobolResult", "AllocationResult"} <= results
    assert results <= set(tolalloc.__all__), results - set(tolalloc.__all__)
    assert "Review" in tolalloc.__all__


def test_every_exception_is_exported():
    raised = {
        name
        for name, obj in vars(errors).items()
        if inspect.isclass(obj) and issubclass(obj, TolallocError)
    }
    assert raised == {
        "TolallocError",
        "StudyError",
        "ParameterError",
        "InfeasibleBudget",
        "NumericalError",
    }
    for name in raised:
        assert getattr(tolalloc, name) is getattr(errors, name) and name in tolalloc.__all__
    assert issubclass(TolallocError, ValueError)


def test_the_package_is_typed():
    """PEP 561 marker (the type hints themselves: tests/test_docstrings.py)."""
    assert (Path(tolalloc.__file__).parent / "py.typed").exists()


# -- the API checks its arguments ------------------------------------------------------


def raises_parameter(parameter, fn, *args, **kwargs):
    with pytest.raises(ParameterError) as info:
        fn(*args, **kwargs)
    assert info.value.parameter == parameter, info.value
    assert str(info.value).startswith(f"{parameter}: ")
    assert "--" not in str(info.value)  # the API speaks Python, not flags
    return info.value


@pytest.mark.parametrize(
    "kwargs, parameter",
    [
        ({"samples": 0}, "samples"),
        ({"samples": -5}, "samples"),
        ({"samples": 2.5}, "samples"),
        ({"samples": True}, "samples"),
        ({"samples": "10"}, "samples"),
        ({"samples": "Auto"}, "samples"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"progress": 3}, "progress"),
        ({"workers": 0}, "workers"),
        ({"backend": object()}, "backend"),
    ],
)
def test_simulate_checks_its_arguments(paper, kwargs, parameter):
    raises_parameter(parameter, tolalloc.simulate, paper, **({"samples": 16} | kwargs))


def test_simulate_wants_a_study_not_its_path(paper):
    err = raises_parameter("study", tolalloc.simulate, str(paper.path), 16)
    assert "load_study" in str(err)


@pytest.mark.parametrize(
    "kwargs, parameter",
    [
        ({"samples": 1000}, "samples"),
        ({"samples": 0}, "samples"),
        ({"samples": 1}, "samples"),
        ({"samples": 64.0}, "samples"),
        ({"seed": -2}, "seed"),
        ({"groups": "body"}, "groups"),
        ({"second_order": "yes"}, "second_order"),
        ({"point": (1.0, 2.0)}, "point"),
        ({"point": "abc"}, "point"),
        ({"point": (0.0, 0.0, 0.0)}, "point"),
        ({"workers": 0}, "workers"),
    ],
)
def test_sobol_checks_its_arguments(paper, kwargs, parameter):
    raises_parameter(parameter, tolalloc.sobol, paper, **({"samples": 64} | kwargs))


@pytest.mark.parametrize(
    "kwargs, parameter",
    [
        ({"samples": 0}, "samples"),  # a 0 is an error, never the default
        ({"sobol_samples": 0}, "sobol_samples"),
        ({"sobol_samples": 1000}, "sobol_samples"),
        ({"seed": -1}, "seed"),
        ({"step": "status"}, "step"),
    ],
)
def test_run_review_checks_its_arguments(paper, kwargs, parameter):
    raises_parameter(parameter, tolalloc.run_review, paper, **kwargs)


@pytest.mark.parametrize("workers", [0, -1, 1.5, True, "2"])
def test_local_backend_refuses_a_bad_worker_count(workers):
    raises_parameter("workers", LocalBackend, workers)


def test_local_backend_defaults_only_for_none():
    import os

    assert LocalBackend(1).workers == 1
    assert LocalBackend(None).workers == (os.cpu_count() or 1)
    raises_parameter("name", get_backend, "spark")
    raises_parameter("scheduler", get_backend, "local", "tcp://127.0.0.1:1")


def test_local_backend_threads_only_when_it_helps():
    import threading

    here = threading.current_thread()

    def task(study, k):
        return k, threading.current_thread() is here

    serial = list(LocalBackend(1).map(task, None, [(k,) for k in range(5)]))
    assert serial == [(k, True) for k in range(5)]
    threaded = list(LocalBackend(2).map(task, None, [(k,) for k in range(5)]))
    assert threaded == [(k, False) for k in range(5)]  # in job order, off this thread
    assert list(LocalBackend(2).map(task, None, [(0,)])) == [(0, True)]  # one job: no pool


@pytest.mark.parametrize("run", [tolalloc.simulate, tolalloc.sobol])
def test_an_analysis_needs_a_tolerance(with_tolerances, run):
    with pytest.raises(StudyError) as info:
        run(with_tolerances(""), 16)
    assert info.value.key == "[tolerances]" and "no tolerances" in str(info.value)


def test_sobol_defaults_are_the_documented_ones(with_tolerances):
    import time

    study = with_tolerances('eps15y = { band = 20, distribution = "uniform" }\ndelta12y = 10\n')
    t = time.perf_counter()
    r = tolalloc.sobol(study)
    wall = time.perf_counter() - t
    assert (r.samples, r.seed, r.groups, r.second_order, r.point) == (
        4096,
        0,
        "source",
        False,
        None,
    )
    assert 0 < r.timing["model_s"] <= r.timing["total_s"] <= wall


@pytest.mark.parametrize(
    "errors_, points, parameter",
    [
        ([[1.0]], None, "errors"),
        (pd.DataFrame({"eps15yy": [1.0]}), None, "errors"),  # a typo is not a zero
        (pd.DataFrame({"eps15y": [np.nan]}), None, "errors"),
        (pd.DataFrame({"eps15y": ["a"]}), None, "errors"),
        (pd.DataFrame({"eps15y": []}), None, "errors"),
        (pd.DataFrame({"eps15y": [1.0]}), [1.0, 2.0], "points"),
        (pd.DataFrame({"eps15y": [1.0]}), [[1.0, np.inf]], "points"),
        (pd.DataFrame({"eps15y": [1.0]}), [["a", "b"]], "points"),
    ],
)
def test_evaluate_checks_its_arguments(paper, errors_, points, parameter):
    raises_parameter(parameter, tolalloc.evaluate, paper, errors_, points)


def test_jacobian_px_checks_points(paper):
    raises_parameter("points", tolalloc.jacobian_px, paper, np.zeros((3, 3)))
    raises_parameter("study", tolalloc.sensitivity_table, "studies/line_scan_paper.toml")


def _measurements():
    return pd.DataFrame(
        {
            "source": ["eps15y"] * 2,
            "value": [-10.0, 10.0],
            "x_mm": [0.0, 0.0],
            "y_mm": [0.0, 0.0],
            "x_px": [1.0, 2.0],
        }
    )


@pytest.mark.parametrize(
    "measurements, threshold, parameter",
    [
        (_measurements(), 0.0, "threshold_pct"),
        (_measurements(), -5.0, "threshold_pct"),
        (_measurements(), float("nan"), "threshold_pct"),
        (_measurements().drop(columns="x_px"), 5.0, "measurements"),
        (_measurements().drop(columns="value"), 5.0, "measurements"),
        (_measurements().assign(source="nope"), 5.0, "measurements"),
        (_measurements().assign(value=1.0), 5.0, "measurements"),  # one value: no slope
        ("m.csv", 5.0, "measurements"),
    ],
)
def test_validate_checks_its_arguments(paper, measurements, threshold, parameter):
    raises_parameter(parameter, tolalloc.validate, paper, measurements, threshold)


def test_validate_says_which_slope_cannot_be_fitted(paper):
    one_value = _measurements().assign(value=1.0)
    err = raises_parameter("measurements", tolalloc.validate, paper, one_value)
    assert "value: source 'eps15y' at key point (0, 0) was set to a single value" in str(err)
    one_pixel = _measurements().assign(x_px=[1.0, np.nan], y_px=[1.0, 2.0])
    err = raises_parameter("measurements", tolalloc.validate, paper, one_pixel)
    assert "x_px: x_px of 'eps15y' at (0, 0) is measured at a single value" in str(err)


# -- the CLI names the flag and exits with the error's code -----------------------------


@pytest.mark.parametrize(
    "args, flag",
    [
        (["review", "{study}", "--sobol-samples", "1000"], "--sobol-samples"),
        (["review", "{study}", "--samples", "0"], "--samples"),
        (["sobol", "{study}", "--samples", "1000"], "--samples"),
        (["sobol", "{study}", "--samples", "64", "--groups", "x"], "--groups"),
        (["simulate", "{study}", "--samples", "100", "--seed", "-1"], "--seed"),
        (["simulate", "{study}", "--samples", "0"], "--samples"),
        (["simulate", "{study}", "--samples", "10", "--backend", "spark"], "--backend"),
        (["allocate", "{study}", "--samples", "0"], "--samples"),
        (["allocate", "{study}", "--yield", "1.5"], "--yield"),
        (["allocate", "{study}", "--budget-x", "-1"], "--budget-x"),
        (["allocate", "{study}", "--sweep", "2:1:3"], "--sweep"),
        (["validate", "{study}", "--measurements", "{csv}", "--threshold", "0"], "--threshold"),
        (["review", "{study}", "-o", "{folder}"], "--output"),
    ],
)
def test_the_cli_names_the_flag(cli, paper, tmp_path, args, flag):
    csv = tmp_path / "m.csv"
    _measurements().to_csv(csv, index=False)
    fill = {"study": paper.path, "csv": csv, "folder": tmp_path}
    result = cli(*(a.format(**fill) for a in args))
    assert result.exit_code == 2, result.output
    line = result.output.strip()
    assert line.startswith(f"error: {flag}: "), line
    assert "Traceback" not in result.output and len(line.splitlines()) == 1
    others = {"--samples", "--sobol-samples"} - {flag}
    assert not any(f"{o}:" in line for o in others), line


@pytest.mark.parametrize(
    "error, code",
    [
        (NumericalError("the solver failed"), 3),
        (InfeasibleBudget("no bands meet the budget"), 2),
        (ParameterError("samples", "expected a positive whole number"), 2),
        (StudyError("expected a number", "s.toml", "[camera] k1"), 2),
        (TolallocError("something"), 2),
    ],
)
def test_exit_codes(cli, paper, monkeypatch, error, code):
    import tolalloc.analysis.sensitivity as sensitivity

    def fail(study):
        raise error

    monkeypatch.setattr(sensitivity, "sensitivity_table", fail)
    result = cli("sensitivity", paper.path)
    assert result.exit_code == code == errors.exit_code(error)
    assert result.output.startswith("error: ") and str(error.detail) in result.output
    assert "Traceback" not in result.output
    if isinstance(error, ParameterError):  # `sensitivity` has no --samples option
        assert "--samples" not in result.output and "samples: " in result.output


def test_a_bug_is_one_line_and_exit_1(cli, paper, monkeypatch):
    import tolalloc.analysis.sensitivity as sensitivity

    def bug(study):
        raise KeyError("oops")

    monkeypatch.setattr(sensitivity, "sensitivity_table", bug)
    result = cli("sensitivity", paper.path)
    assert result.exit_code == 1
    assert "internal error" in result.output and "KeyError" in result.output
    assert "Traceback" not in result.output


def test_the_cli_lets_exits_and_interrupts_through(cli, paper, monkeypatch):
    import typer

    import tolalloc.analysis.sensitivity as sensitivity

    def leave(study):
        raise typer.Exit(4)

    monkeypatch.setattr(sensitivity, "sensitivity_table", leave)
    result = cli("sensitivity", paper.path)
    assert result.exit_code == 4 and "internal error" not in result.output


def test_a_traceback_on_request(cli, paper, monkeypatch):
    import tolalloc.analysis.sensitivity as sensitivity

    def bug(study):
        raise KeyError("oops")

    monkeypatch.setattr(sensitivity, "sensitivity_table", bug)
    monkeypatch.setenv("TOLALLOC_TRACEBACK", "1")
    result = cli("sensitivity", paper.path)
    assert isinstance(result.exception, KeyError)


@pytest.mark.parametrize(
    "text, value", [("auto", "auto"), ("1e3", 1000), ("1_000", 1000), ("12", 12), ("2.0", 2)]
)
def test_samples_option_parses(text, value):
    from tolalloc.cli import parse_samples

    assert parse_samples(text) == value


@pytest.mark.parametrize("text", ["abc", "0", "-3", "2.5", "nan", "inf", "Auto", ""])
def test_samples_option_refuses(text):
    from tolalloc.cli import parse_samples

    raises_parameter("samples", parse_samples, text)


def test_version(cli):
    result = cli("--version")
    assert result.exit_code == 0 and result.output.strip() == f"tolalloc {tolalloc.__version__}"
    proc = subprocess.run(
        [sys.executable, "-m", "tolalloc", "--version"], capture_output=True, text=True
    )
    assert proc.returncode == 0 and proc.stdout.strip() == f"tolalloc {tolalloc.__version__}"


# -- the checks themselves, at their boundaries ------------------------------------------


@pytest.mark.parametrize(
    "check, good, bad",
    [
        ("positive_int", [1, 7, np.int64(3)], [0, -1, 1.0, True, "1", None]),
        ("seed", [0, 5, np.uint32(2)], [-1, 0.0, False, "0"]),
        ("power_of_two", [2, 4, 1024], [0, 1, 3, 6, 1000, 4.0, True]),
        ("positive_number", [1e-9, 2, 2.5], [0, -1.0, float("inf"), float("nan"), True, "2"]),
        ("fraction", [1e-6, 0.5, 0.999], [0, 1, 1.5, float("nan"), True, "0.5"]),
    ],
)
def test_argument_checks_at_their_boundaries(check, good, bad):
    from tolalloc import arguments

    fn = getattr(arguments, check)
    for value in good:
        assert fn("p", value) == value
    for value in bad:
        raises_parameter("p", fn, "p", value)


def test_choice_flag_and_callback_checks():
    from tolalloc import arguments

    assert arguments.choice("m", "rss", ("rss", "wc")) == "rss"
    raises_parameter("m", arguments.choice, "m", "RSS", ("rss", "wc"))
    raises_parameter("m", arguments.choice, "m", None, ("rss", "wc"))
    assert arguments.flag("f", np.bool_(True)) is True and arguments.flag("f", False) is False
    raises_parameter("f", arguments.flag, "f", 1)
    assert arguments.callback("c", None) is None and arguments.callback("c", print) is print
    raises_parameter("c", arguments.callback, "c", "print")
    P = arguments.points("q", [[1, 2]])
    assert P.dtype == float and P.shape == (1, 2)
    raises_parameter("q", arguments.points, "q", np.zeros((0, 2)))
