"""Inputs an outside check of robustness found mishandled (session 8): messages that
mangled the user's text, TOML files that an editor wrote, a validate file without pixel
values, quantiles of small runs."""

from __future__ import annotations

import pytest

import tolalloc


def test_an_error_message_keeps_the_users_text(cli, paper):
    """rich read ':b:' as an emoji code: 'a:b:c' was echoed as 'a🅱c'."""
    result = cli("allocate", paper.path, "--sweep", "a:b:c")
    assert result.exit_code == 2
    assert "'a:b:c'" in result.output


def test_a_byte_order_mark_is_not_a_statement(cli, paper_text, tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + paper_text.encode())
    assert tolalloc.load_study(path).name == "line_scan_paper"
    assert cli("sensitivity", path, "--json").exit_code == 0


def test_a_key_given_twice_is_named_as_such(cli, paper_text, write_study):
    path = write_study(paper_text.replace("\ndelta12y = 10\n", "\ndelta12x = 11\n"))
    result = cli("sensitivity", path)
    assert result.exit_code == 2
    assert "a key given twice" in result.output and str(path) in " ".join(result.output.split())


def test_validate_without_a_pixel_value_is_refused(cli, paper, tmp_path):
    """It printed half a table, then an internal error (exit 1)."""
    path = tmp_path / "m.csv"
    path.write_text("source,value,x_mm,y_mm,x_px,y_px\ndelta12x,5,0,0,,\ndelta12x,6,0,0,,\n")
    result = cli("validate", paper.path, "--measurements", path)
    assert result.exit_code == 2, result.output
    assert "no row has an x_px or y_px value" in result.output
    assert "internal error" not in result.output


@pytest.mark.parametrize("seed", range(12))
def test_a_quantile_never_passes_the_maximum(paper, seed):
    """In a run of a few machines the top quantiles fall in the maximum's histogram bin,
    where interpolation could place them above the maximum itself."""
    sim = tolalloc.simulate(paper, 8, seed=seed)
    for d in "xy":
        q = sim.quantiles[d]
        assert max(v for k, v in q.items() if k != "max") <= q["max"], (d, q)
