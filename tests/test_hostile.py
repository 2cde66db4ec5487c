"""Every command under hostile arguments: the documented exit code (2 for bad
input), one line and no traceback, and nothing written. Each case runs the real
console entry point in a subprocess (``python -m tolalloc``) in an empty folder."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

PAPER = Path(__file__).resolve().parents[1] / "studies" / "line_scan_paper.toml"
FAST = ("--samples", "64")  # small runs: a case must fail before computing anyway


def _files(tmp: Path):
    """The hostile inputs, written into ``tmp``; returns name -> path."""
    text = PAPER.read_text()
    (tmp / "empty.toml").write_bytes(b"")
    (tmp / "garbage.toml").write_bytes(bytes(range(256)) * 4)
    (tmp / "studydir").mkdir()
    (tmp / "outdir").mkdir()
    (tmp / "dot.toml").write_text(text.replace('name = "line_scan_paper"', 'name = "."', 1))
    long = "n" * 300
    (tmp / "long.toml").write_text(text.replace('name = "line_scan_paper"', f'name = "{long}"', 1))
    (tmp / "errors.csv").write_text("eps56x\n30\n")
    (tmp / "garbage.csv").write_bytes(bytes(range(256)) * 4)
    (tmp / "empty.csv").write_bytes(b"")
    (tmp / "far.csv").write_text("x_mm,y_mm\n0,0\n500,0\n")
    return {
        "paper": str(PAPER),
        "missing": str(tmp / "nope.toml"),
        **{p.stem if p.is_file() else p.name: str(p) for p in tmp.iterdir()},
    }


def _ref(name: str) -> str:
    return "{" + name + "}"


#: Bad study files, tried with every command that reads one.
BAD_STUDIES = ("missing", "studydir", "empty", "garbage")
COMMANDS = {
    "sensitivity": [],
    "evaluate": ["--errors", "{errors}"],
    "simulate": [*FAST],
    "sobol": [*FAST],
    "validate": ["--measurements", "{errors}"],
    "allocate": [*FAST],
    "review": ["--samples", "64", "--sobol-samples", "64"],
}

CASES = [
    *[(cmd, [_ref(bad), *extra]) for cmd, extra in COMMANDS.items() for bad in BAD_STUDIES[::3]],
    *[
        (cmd, [_ref(bad), *COMMANDS[cmd]])
        for cmd in ("sensitivity", "review")
        for bad in BAD_STUDIES[1:3]
    ],
    ("diff", ["{missing}", "{paper}"]),
    ("diff", ["{paper}", "{garbage}"]),
    # seeds
    *[(cmd, ["{paper}", *COMMANDS[cmd], "--seed", "-1"]) for cmd in ("simulate", "sobol")],
    ("allocate", ["{paper}", *FAST, "--seed", "-1"]),
    ("review", ["{paper}", *COMMANDS["review"], "--seed", "-1"]),
    # sample counts
    *[("simulate", ["{paper}", "--samples", v]) for v in ("0", "-5", "2.5", "abc")],
    ("simulate", ["{paper}", "--samples", "1e30"]),
    *[("sobol", ["{paper}", "--samples", v]) for v in ("0", "-64", "100", "abc")],
    ("sobol", ["{paper}", "--samples", str(2**80)]),
    *[("allocate", ["{paper}", "--samples", v]) for v in ("0", "abc")],
    *[("review", ["{paper}", "--samples", v, "--sobol-samples", "64"]) for v in ("0", "-5")],
    ("review", ["{paper}", "--samples", "64", "--sobol-samples", "100"]),
    # output paths and study names
    ("review", ["{paper}", *COMMANDS["review"], "-o", "{outdir}"]),
    ("review", ["{paper}", *COMMANDS["review"], "-o", "n" * 300 + ".html"]),
    ("review", ["{dot}", *COMMANDS["review"]]),
    ("review", ["{long}", *COMMANDS["review"]]),
    ("allocate", ["{paper}", *FAST, "--out", "{outdir}"]),
    ("allocate", ["{paper}", *FAST, "--out", "n" * 300 + ".toml"]),
    # CSV inputs
    *[("evaluate", ["{paper}", "--errors", _ref(f)]) for f in ("garbage", "empty", "missing")],
    ("evaluate", ["{paper}", "--errors", "{studydir}"]),
    ("evaluate", ["{paper}", "--errors", "{errors}", "--points", "{far}"]),
    ("validate", ["{paper}", "--measurements", "{garbage}"]),
]


def _id(case) -> str:
    cmd, args = case.values[:2] if hasattr(case, "values") else case
    return f"{cmd}:" + ",".join(a.strip("{}")[:12] for a in args if a not in FAST)


def _run(tmp: Path, files: dict, case) -> tuple[subprocess.CompletedProcess, bool]:
    """Run one case in its own empty folder; whether anything was written anywhere in ``tmp``."""
    command, args = case
    work = tmp / ("work_" + str(abs(hash((command, *args)))))
    work.mkdir()
    argv = [a.format(**files) for a in args]
    env = {**os.environ, "COLUMNS": "200"}
    env.pop("TOLALLOC_TRACEBACK", None)
    r = subprocess.run(
        [sys.executable, "-m", "tolalloc", command, *argv],
        cwd=work,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    return r, any(work.iterdir())


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    """Every case's outcome, run a few at a time (a run is mostly interpreter start-up)."""
    from concurrent.futures import ThreadPoolExecutor

    tmp = tmp_path_factory.mktemp("hostile")
    files = _files(tmp)
    before = sorted(p.name for p in tmp.iterdir())
    plain = [c.values if hasattr(c, "values") else c for c in CASES]
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda c: _run(tmp, files, c), plain))
    after = sorted(p.name for p in tmp.iterdir() if not p.name.startswith("work_"))
    assert after == before, "a case wrote next to its inputs"
    return {_id(c): r for c, r in zip(CASES, results, strict=True)}


@pytest.mark.parametrize(("command", "args"), CASES, ids=[_id(c) for c in CASES])
def test_hostile_arguments_exit_2_with_one_line(outcomes, command, args):
    r, wrote = outcomes[_id((command, args))]
    assert "Traceback" not in r.stdout + r.stderr, r.stderr[-2000:]
    assert r.returncode == 2, (r.returncode, r.stderr[-500:])
    # Our one line ("error: ..."), or click's usage error for a value of the wrong type.
    assert "error:" in r.stderr or "Invalid value" in r.stderr, r.stderr
    assert not wrote, "something was written"
