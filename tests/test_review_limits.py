"""The review refuses up front what its Sobol ranking or its allocation would refuse later.

Without the checks at the start of ``run_review`` the sensitivities and the
Monte Carlo run first and the refusal comes only after them: the API tests
record the review's steps and find none, the CLI tests ask for one line, exit 2,
no traceback, nothing written, within seconds.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import assert_refused_in_one_line

import tolalloc
from tolalloc.analysis.ranking import MAX_EVALUATIONS
from tolalloc.analysis.sampling import space_for
from tolalloc.analysis.stacks import MAX_SURROGATE_POINTS
from tolalloc.errors import ParameterError, StudyError
from tolalloc.report.review import run_review

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "line_scan_paper.toml"
#: SALib's N (at most 2^24) whose ranking of the paper study exceeds MAX_EVALUATIONS.
TOO_MANY_SOBOL = 1 << 23


def field(text: str, nx: int, ny: int) -> str:
    """The study's text with an ``nx`` by ``ny`` field (its ``[field]`` table's counts)."""
    head, _, rest = text.partition("[field]")
    table, sep, tail = rest.partition("\n[")
    lines = [
        f"nx = {nx}" if ln.startswith("nx = ") else f"ny = {ny}" if ln.startswith("ny = ") else ln
        for ln in table.split("\n")
    ]
    new = head + "[field]" + "\n".join(lines) + sep + tail
    assert f"\nnx = {nx}\n" in new and f"\nny = {ny}\n" in new
    return new


@pytest.fixture(scope="module")
def wide(tmp_path_factory):
    """The paper study, allocation enabled, on a field just over the surrogate's limit."""
    n = int(MAX_SURROGATE_POINTS**0.5) + 1
    path = tmp_path_factory.mktemp("wide") / "wide.toml"
    path.write_text(field(PAPER.read_text(), n, n))
    return path


def run(*args, cwd):
    t = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-m", "tolalloc", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
    )
    return p, time.perf_counter() - t


def test_sobol_too_long_is_refused_before_any_analysis(paper):
    groups = len(set(space_for(paper).groups))
    machines = TOO_MANY_SOBOL * (groups + 2)  # Saltelli, first order
    assert machines * len(paper.field_mm) > MAX_EVALUATIONS  # the case is real
    steps = []
    with pytest.raises(ParameterError) as exc:
        run_review(paper, samples=64, sobol_samples=TOO_MANY_SOBOL, step=steps.append)
    assert exc.value.parameter == "sobol_samples"
    assert "model evaluations" in str(exc.value)
    assert steps == []


def test_field_too_large_for_the_allocation_is_refused_before_any_analysis(wide):
    study = tolalloc.load_study(wide)
    assert study.allocation.enabled and len(study.field_mm) > MAX_SURROGATE_POINTS
    steps = []
    with pytest.raises(StudyError) as exc:
        run_review(study, samples=64, sobol_samples=64, step=steps.append)
    assert exc.value.key == "[field]" and "surrogate" in str(exc.value)
    assert steps == []


def test_the_bundled_studies_pass_the_checks(paper):
    # The checks refuse only what the analyses would: the paper's review sizes pass.
    from tolalloc.analysis.ranking import check_sobol
    from tolalloc.analysis.stacks import check_surrogate_size
    from tolalloc.report.review import DEFAULTS

    for path in (PAPER, ROOT / "studies" / "line_scan_paper_calibrated.toml"):
        study = tolalloc.load_study(path)
        check_sobol(study, DEFAULTS["sobol_samples"])
        check_surrogate_size(study)


@pytest.mark.parametrize(
    "case, words",
    [
        ("sobol", ["--sobol-samples:", "model evaluations"]),
        ("allocation", ["[field]", "surrogate", "at most"]),
    ],
)
def test_review_cli_refuses_in_one_line_and_writes_nothing(wide, tmp_path, case, words):
    if case == "sobol":
        args = ("review", PAPER, "--samples", "64", "--sobol-samples", TOO_MANY_SOBOL)
    else:
        args = ("review", wide, "--samples", "64", "--sobol-samples", "64")
    p, seconds = run(*args, cwd=tmp_path)
    assert_refused_in_one_line(p, words)
    assert list(tmp_path.iterdir()) == []  # no reports/ folder, no temporary file
    assert seconds < 20  # the interpreter and the study; no analysis
