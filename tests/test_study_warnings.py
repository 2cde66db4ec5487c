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


def _reversal_messages(paper_text, write_study, line, name):
    import re

    text = re.sub(rf"^{line.split(' = ')[0]} = .*$", line, paper_text, count=1, flags=re.M)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tolalloc.load_study(write_study(text, name))
    return [str(w.message) for w in caught if "runs backwards" in str(w.message)]


def test_a_lead_error_that_can_run_the_scan_backwards_warns(paper_text, write_study):
    """Lead error A sin(2 pi q / p): camera x along the rail is 1 + A 2 pi / p cos(...) of its
    rate, so at A = 300 um, p = 1.5 mm (1.26) some machines' scan turns back; at 100 um
    (0.42) none does. The slope is the closed form, printed to two decimals."""
    steep = 'delta23sx = { band = 300, profile = "periodic", period_mm = 1.5, lock = true }'
    (message,) = _reversal_messages(paper_text, write_study, steep, "steep.toml")
    assert "delta23sx" in message and f"{0.3 * 2 * 3.141592653589793 / 1.5:.2f}" in message
    gentle = steep.replace("band = 300", "band = 100")
    assert _reversal_messages(paper_text, write_study, gentle, "gentle.toml") == []


def test_a_yaw_that_can_run_the_scan_backwards_warns_through_its_lever(paper_text, write_study):
    """A periodic yaw of the rail moves camera x by the point's lever arm (its y, up to
    100 mm at the field's edge) times the angle: 1000 arcsec at a 2 mm period tilts the
    scan by 100 mm x 4.85e-3 rad x pi / mm = 1.52 and warns; at a 20 mm period, 0.15."""
    paper = tolalloc.load_study(write_study(paper_text, "p.toml"))
    lever = abs(paper.model.jacobian([[0.0, 100.0]])[0, 0, paper.sources.index("eps23sz")])
    assert lever == 100.0  # object mm per rad: the yaw's arm is the point's y
    line = 'eps23sz = { band = 1000, profile = "periodic", period_mm = 2.0, lock = true }'
    (message,) = _reversal_messages(paper_text, write_study, line, "yaw.toml")
    slope = lever * 1000 / 206264.80624709636 * 2 * 3.141592653589793 / 2.0
    slope += 5e-3 * 2 * 3.141592653589793 / 10.0  # the study's own 5 um, 10 mm lead error
    assert "eps23sz" in message and f"{slope:.2f}" in message
    long = line.replace("period_mm = 2.0", "period_mm = 20.0")
    assert _reversal_messages(paper_text, write_study, long, "long.toml") == []
