"""Tables on a terminal and in a file: every source name and every number whole.

rich shrinks a table that is wider than the console and cuts cells with "…"
(``delt…``, ``106.``): each command that prints a table is run at 80 columns, once
redirected (typer's runner, not a terminal) and once on a terminal of 80 columns,
on a machine whose joints have long names; the names and numbers its JSON gives
must appear whole in the text. Output that is not a terminal is not wrapped."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from tolalloc import cli

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "line_scan_paper.toml"
LONG = {"15": "gantrybeam", "56": "camerabracket"}  # epscamerabracketx: 17 characters
ELLIPSIS = ("…", "...")


def long_names(text: str) -> str:
    for old, new in LONG.items():
        text = text.replace(f'name = "{old}"', f'name = "{new}"')
        text = re.sub(rf"^(delta|eps){old}([xyz]) =", rf"\g<1>{new}\2 =", text, flags=re.M)
    return text


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    from test_validation import synthetic

    import tolalloc

    d = tmp_path_factory.mktemp("terminal")
    study = d / "long.toml"
    study.write_text(long_names(PAPER.read_text()))
    changed = study.read_text().replace("delta12x = 10", "delta12x = 7.5")
    changed = changed.replace("epscamerabracketx = { band = 30", "epscamerabracketx = { band = 25")
    (d / "long_b.toml").write_text(changed)
    df, _ = synthetic(tolalloc.load_study(PAPER), np.random.default_rng(6))
    df["source"] = df.source.map({"eps15y": "epsgantrybeamy", "eps56x": "epscamerabracketx"})
    df.to_csv(d / "m.csv", index=False)
    errors = pd.DataFrame(
        [[1.0, 2.5, 12.0], [-3.0, 0.0, 1e-4]],
        columns=["deltagantrybeamx", "epscamerabrackety", "delta12z"],
    )
    errors.to_csv(d / "e.csv", index=False)
    return d


COMMANDS = {
    "sensitivity": lambda d: ["sensitivity", d / "long.toml"],
    "simulate": lambda d: ["simulate", d / "long.toml", "--samples", "2048"],
    "sobol": lambda d: ["sobol", d / "long.toml", "--samples", "16"],
    "validate": lambda d: ["validate", d / "long.toml", "--measurements", d / "m.csv"],
    "allocate": lambda d: ["allocate", d / "long.toml", "--samples", "1024"],
    "diff": lambda d: ["diff", d / "long.toml", d / "long_b.toml"],
    "evaluate": lambda d: ["evaluate", d / "long.toml", "--errors", d / "e.csv"],
}


def expected(command, data) -> list[str]:
    """The source names and numbers the text must show whole, formatted as the table does."""
    if command == "sensitivity":
        rows = [r for r in data if r["max_abs"] > 0]
        numbers = [f"{r['max_abs']:.5g} {r['max_abs_px']:.4g} {r['share_pct']:.1f}" for r in rows]
        return [r["name"] for r in rows] + " ".join(numbers).split()
    if command == "simulate":
        keys = ("p50", "p95", "p99", "p99_73", "max", "wc_px", "rss_px", "bender_px")
        return [f"{data[d][k]:.3f}" for d in "xy" for k in keys]
    if command == "sobol":
        rows = data["indices"]
        return [r["name"] for r in rows] + [f"{r[k]:.3f}" for r in rows for k in ("S1", "ST")]
    if command == "validate":
        rows = data["sensitivities"]
        numbers = [f"{r['measured']:.5g} {r['measured_se']:.2g} {r['predicted']:.5g}" for r in rows]
        return [r["source"] for r in rows] + " ".join(numbers).split()
    if command == "allocate":
        bands = data["tolerances"]
        return list(bands) + [f"{v:g}" for v in bands.values()]
    if command == "diff":
        rows = [r for r in data["sources"] if r["change"] != "same"]
        return [r["name"] for r in rows] + [f"{r['new_band']:g}" for r in rows]
    return []  # evaluate: CSV, checked line by line


def whole(token: str, text: str) -> bool:
    return re.search(rf"(?<![\w.]){re.escape(token)}(?![\w.])", text) is not None


@pytest.fixture(scope="module")
def as_json(files):
    runner = CliRunner()
    out = {}
    for name, args in COMMANDS.items():
        if name != "evaluate":
            result = runner.invoke(cli.app, [str(a) for a in args(files)] + ["--json"])
            assert result.exit_code == 0, result.output
            out[name] = json.loads(result.stdout)
    return out


def check(command, text, data):
    assert not any(e in text for e in ELLIPSIS), text
    missing = [t for t in expected(command, data) if not whole(t, text)]
    assert not missing, f"{command}: not whole in the text: {missing}\n{text}"
    if command == "evaluate":
        lines = text.strip().splitlines()
        assert lines[0] == "row,x_mm,y_mm,err_x_mm,err_y_mm,err_x_px,err_y_px"
        assert all(line.count(",") == 6 for line in lines) and len(lines) == 1 + 2 * 132


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_redirected_tables_are_whole_and_not_wrapped(command, files, as_json):
    result = CliRunner().invoke(
        cli.app, [str(a) for a in COMMANDS[command](files)], env={"COLUMNS": "80"}
    )
    assert result.exit_code == 0, result.output
    check(command, result.stdout, as_json.get(command))
    if command == "allocate":  # a long line runs on in a file: one status line
        (status,) = [s for s in result.stdout.splitlines() if s.startswith("status ")]
        assert len(status) > 80 and status.rstrip().endswith(") px")


@pytest.mark.parametrize("command", sorted(set(COMMANDS) - {"evaluate"}))
def test_terminal_tables_at_80_columns_are_whole(command, files, as_json, monkeypatch):
    terminal = cli.WholeConsole(force_terminal=True, width=80, color_system=None)
    monkeypatch.setattr(cli, "out", terminal)
    result = CliRunner().invoke(cli.app, [str(a) for a in COMMANDS[command](files)])
    assert result.exit_code == 0, result.output
    check(command, result.stdout, as_json[command])


def test_a_table_that_fits_compactly_fits_the_terminal(monkeypatch, tmp_path):
    """The paper's validate table (90 columns framed) drops its frame to fit 80."""
    from test_validation import synthetic

    import tolalloc

    df, _ = synthetic(tolalloc.load_study(PAPER), np.random.default_rng(6))
    df.to_csv(tmp_path / "m.csv", index=False)
    terminal = cli.WholeConsole(force_terminal=True, width=80, color_system=None)
    monkeypatch.setattr(cli, "out", terminal)
    result = CliRunner().invoke(
        cli.app, ["validate", str(PAPER), "--measurements", str(tmp_path / "m.csv")]
    )
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert max(len(s) for s in lines) <= 80, result.stdout
    assert sum(whole("eps56x", s) and whole("mm/rad", s) for s in lines) == 5


def test_the_console_keeps_every_cell_whole(capsys):
    from rich.table import Table

    def table():
        t = Table(title="a title longer than the terminal is wide, which may wrap")
        for col in ("source", "value with a long header", "note"):
            t.add_column(col)
        t.add_row("deltaverylongjointnamex", "-1234.56789", "a note of several words")
        return t

    for width in (20, 40, 200):
        for terminal in (True, False):
            console = cli.WholeConsole(force_terminal=terminal, width=width, color_system=None)
            console.print(table())
            text = capsys.readouterr().out
            assert not any(e in text for e in ELLIPSIS), text
            for token in ("deltaverylongjointnamex", "-1234.56789", "a note of several words"):
                assert token in text, (width, terminal, text)
            if not terminal:  # nothing wraps: one line per row
                assert "value with a long header" in text, text
    console = cli.WholeConsole(force_terminal=False, width=40, color_system=None)
    console.print("x" * 30 + " " + "y" * 30)
    assert capsys.readouterr().out == "x" * 30 + " " + "y" * 30 + "\n"
