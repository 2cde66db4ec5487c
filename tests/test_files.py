"""Atomic outputs: locks, stale temporary files, concurrent writers, path checks."""

import os
import threading
import time
from pathlib import Path

import pytest

from tolalloc import files
from tolalloc.errors import ParameterError, TolallocError


def test_stale_temporary_file_of_a_killed_run_is_removed_on_next_write(tmp_path):
    target = tmp_path / "study.html"
    stale = tmp_path / ".study.html.abcd1234.tmp"  # what a kill at the rename leaves
    stale.write_text("half")
    other = tmp_path / ".other.html.abcd1234.tmp"  # not ours to touch
    other.write_text("x")
    files.write_atomic(target, "<html></html>", overwrite=True)
    assert target.read_text() == "<html></html>"
    assert not stale.exists()
    assert other.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        ".other.html.abcd1234.tmp",
        ".study.html.lock",
        "study.html",
    ]


def test_failed_write_leaves_no_temporary_file(tmp_path, monkeypatch):
    target = tmp_path / "r.html"

    def boom(*a):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(TolallocError, match="No space left"):
        files.write_atomic(target, "data", overwrite=True)
    assert not list(tmp_path.glob("*.tmp"))
    assert not target.exists()


def test_never_overwrite_refuses_existing(tmp_path):
    target = tmp_path / "revB.toml"
    files.write_atomic(target, "a", overwrite=False)
    with pytest.raises(TolallocError, match="never overwritten"):
        files.write_atomic(target, "b", overwrite=False)
    assert target.read_text() == "a"


def test_second_writer_waits_for_the_lock_and_is_told_it_replaced(tmp_path, monkeypatch):
    target = tmp_path / "r.html"
    before = files.snapshot(target)  # both runs start before either has written
    inside = threading.Event()
    release = threading.Event()
    real = files._write_locked

    def slow(path, data, overwrite):
        if data == "first":
            inside.set()
            release.wait(5)
        real(path, data, overwrite)

    monkeypatch.setattr(files, "_write_locked", slow)
    out = {}
    t = threading.Thread(
        target=lambda: out.setdefault(
            "a", files.write_output(target, "first", True, previous=before)
        )
    )
    t.start()
    assert inside.wait(5)
    done = threading.Event()

    def second():
        out["b"] = files.write_output(target, "second", True, previous=before)
        done.set()

    t2 = threading.Thread(target=second)
    t2.start()
    time.sleep(0.2)
    assert not done.is_set()  # waiting for the first writer's lock
    release.set()
    t.join(5)
    t2.join(5)
    assert out["a"].replaced_other_run is False
    assert out["b"].replaced_other_run is True
    assert target.read_text() == "second"


def test_unchanged_target_is_not_reported_replaced(tmp_path):
    target = tmp_path / "r.html"
    target.write_text("old")
    before = files.snapshot(target)
    assert files.write_output(target, "new", True, previous=before).replaced_other_run is False


@pytest.mark.parametrize(
    "name, match",
    [
        ("reports", "is a folder"),
        (".", "is a folder"),
        ("..", "is a folder"),
        (".hidden.html", "hidden"),
        ("x" * 300 + ".html", "bytes; at most"),
    ],
)
def test_output_path_checked_before_computation(tmp_path, name, match):
    (tmp_path / "reports").mkdir()
    with pytest.raises(ParameterError, match=match) as err:
        files.check_output_path(tmp_path / name, overwrite=True, parameter="out")
    assert err.value.parameter == "out"


def test_output_path_in_unwritable_or_existing(tmp_path):
    (tmp_path / "f.toml").write_text("x")
    with pytest.raises(ParameterError, match="exists already"):
        files.check_output_path(tmp_path / "f.toml", overwrite=False)
    assert files.check_output_path(tmp_path / "new" / "deeper" / "f.html", True).name == "f.html"
    with pytest.raises(ParameterError, match="cannot write"):
        files.check_output_path(tmp_path / "f.toml" / "inside.html", True)


def test_only_an_earlier_report_is_replaced(tmp_path):
    old = tmp_path / "old.html"
    old.write_text("<!DOCTYPE html>\n<html><head><title>Design review: x</title>")  # before the tag
    new = tmp_path / "new.html"
    new.write_text('<!DOCTYPE html>\n<meta name="generator" content="tolalloc">')
    for report in (old, new):
        assert files.check_output_path(report, True, "output", files.REPORT_MARKS) == report
    for other in ("study.toml", "table.csv", "notes.html"):
        (tmp_path / other).write_text("[study]\nname = 'x'\n")
        with pytest.raises(ParameterError, match="not an earlier report") as err:
            files.check_output_path(tmp_path / other, True, "output", files.REPORT_MARKS)
        assert err.value.parameter == "output"
        assert files.check_output_path(tmp_path / other, True) == tmp_path / other  # no marks
    with pytest.raises(TolallocError, match="not an earlier report"):  # appeared during a run
        files.write_output(tmp_path / "study.toml", "<html>", True, marks=files.REPORT_MARKS)
    assert (tmp_path / "study.toml").read_text() == "[study]\nname = 'x'\n"
    files.write_output(old, "<html>new</html>", True, marks=files.REPORT_MARKS)
    assert old.read_text() == "<html>new</html>"


def test_a_report_is_known_by_its_first_bytes_and_the_probe_leaves_nothing(tmp_path):
    late = tmp_path / "late.html"
    late.write_bytes(b"x" * files._HEAD_BYTES + files.REPORT_MARKS[0])  # the mark too late
    assert not files.replaceable(late, files.REPORT_MARKS)
    assert files.replaceable(late, ())
    folder = tmp_path / "out"
    folder.mkdir()
    files.check_output_path(folder / "r.html", True, "output")
    assert list(folder.iterdir()) == []  # the probe's file is gone


def test_a_folder_that_refuses_files_is_found_before_the_run():
    if not Path("/proc/self").exists():
        pytest.skip("needs Linux's /proc, where no file can be created, even by root")
    with pytest.raises(ParameterError, match="cannot write in the folder '/proc'"):
        files.check_output_path(Path("/proc/x.html"), True, "output")


def test_review_refuses_to_replace_its_own_study(cli, paper_text, write_study):
    path = write_study(paper_text)
    result = cli("review", path, "-o", path, "--samples", "16", "--sobol-samples", "2")
    assert result.exit_code == 2
    assert "--output" in result.output and "not an earlier report" in result.output
    assert path.read_text() == paper_text


def test_review_says_when_it_replaced_another_runs_report(
    cli, paper_text, write_study, monkeypatch
):
    import json

    from tolalloc import files as f

    path = write_study(paper_text.replace("samples = 16384", "samples = 2048"))
    out = path.parent / "r.html"
    real = f.snapshot

    def and_meanwhile(target):
        # Another run writes the same report right after this one has started.
        seen = real(target)
        out.write_text('<html><meta name="generator" content="tolalloc">the other run</html>')
        return seen

    monkeypatch.setattr(f, "snapshot", and_meanwhile)
    args = ["review", str(path), "-o", str(out), "--samples", "2048", "--sobol-samples", "64"]
    result = cli(*args, "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["replaced_other_run"] is True
    assert "the other run" not in out.read_text()
