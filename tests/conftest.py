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
