from __future__ import annotations

import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "line_scan_paper.toml"
sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="session")
def paper():
    import tolalloc

    return tolalloc.load_study(PAPER)


@pytest.fixture
def paper_text():
    return PAPER.read_text()


@pytest.fixture
def write_study(tmp_path):
    def write(text, name="study.toml"):
        path = tmp_path / name
        path.write_text(text)
        return path

    return write


@pytest.fixture
def cli():
    from tolalloc.cli import app

    runner = CliRunner()

    def run(*args):
        return runner.invoke(app, [str(a) for a in args])

    return run


@pytest.fixture
def with_tolerances(paper_text, write_study):
    """A copy of the paper study with its [tolerances] replaced by ``body``."""
    import tolalloc

    def make(body, name="study.toml", replace=()):
        text = paper_text.split("[tolerances]")[0]
        for old, new in replace:
            assert old in text, old
            text = text.replace(old, new)
        return tolalloc.load_study(write_study(text + "[tolerances]\n" + body, name))

    return make


@pytest.fixture
def at_points(paper_text, write_study):
    """A copy of the paper study with ``[tolerances]`` replaced by ``body`` and its
    field by the listed points ``[[x_mm, y_mm], ...]``."""
    import re

    import tolalloc

    def make(body, points=((0.0, 0.0),), name="points.toml"):
        field = "[field]\npoints = [" + ", ".join(f"[{x}, {y}]" for x, y in points) + "]\n"
        text, count = re.subn(r"\[field\].*?(?=\n\[)", field, paper_text, count=1, flags=re.S)
        assert count == 1
        text = text.split("[tolerances]")[0] + "[tolerances]\n" + body
        return tolalloc.load_study(write_study(text, name))

    return make


# Headless Chromium as the browser tests launch it (Debian's build; no network).
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

#: Standard deviation in x pixels of the object's x translation with band 10 um = 3 sigma.
TRANSLATION_SIGMA_PX = 10.0 / 3.0 * 1e-3 / 0.0304


def one_point_text(paper_text, budget_x_px, tolerances="delta12x = 10\n", budget_y_px=100.0):
    """The paper machine at one field point (0, 0) with only ``tolerances``: the x error of
    ``delta12x`` is the object's x translation exactly, so its yield has a closed form."""
    import re

    text = re.sub(
        r"\[field\].*?(?=\n\[budget\])", "[field]\npoints = [[0.0, 0.0]]\n", paper_text, flags=re.S
    )
    text = text.replace("x_px = 2.0", f"x_px = {budget_x_px!r}")
    text = text.replace("y_px = 2.0", f"y_px = {budget_y_px!r}")
    return text[: text.index("[tolerances]")] + "[tolerances]\n" + tolerances


def assert_refused_in_one_line(proc, words) -> None:
    """A subprocess refused its input as the CLI promises: exit 2, no traceback, one
    line on stderr holding every one of ``words``."""
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    line = proc.stderr.strip()
    assert len(line.splitlines()) == 1, line
    for w in words:
        assert w in line, line
