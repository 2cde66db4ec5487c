"""Warnings at load: a field that cannot resolve a periodic rail profile."""

from __future__ import annotations

import subprocess
import sys
import warnings

import tolalloc
from tolalloc.study.types import StudyWarning


def test_paper_grid_of_the_paper_warns_about_its_lead_error(paper_text, write_study):
    # 11 columns 20 mm apart: two periods of the 10 mm lead error, one phase.
    path = write_study(paper_text.replace("nx = 12", "nx = 11"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tolalloc.load_study(path)
    messages = [str(w.message) for w in caught if issubclass(w.category, StudyWarning)]
    assert len(messages) == 1
    assert str(path) in messages[0] and "delta23sx" in messages[0] and "1 phase" in messages[0]


def test_bundled_study_loads_without_warning(paper):
    with warnings.catch_warnings():
        warnings.simplefilter("error", StudyWarning)
        tolalloc.load_study(paper.path)


def test_the_command_line_prints_one_line_per_warning(paper_text, write_study):
    path = write_study(paper_text.replace("nx = 12", "nx = 11"))
    out = subprocess.run(
        [sys.executable, "-m", "tolalloc", "sensitivity", str(path), "--json"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0
    lines = [s for s in out.stderr.splitlines() if s.strip()]
    assert len(lines) == 1 and lines[0].startswith("warning: ") and "Traceback" not in out.stderr
