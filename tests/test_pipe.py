"""A reader that closes the pipe early (``tolalloc evaluate ... | head``) is not an error."""

import subprocess
import sys

import numpy as np
import pandas as pd


def test_a_closed_pipe_ends_quietly_with_the_shell_s_code(paper, tmp_path):
    rng = np.random.default_rng(0)
    errors = pd.DataFrame(rng.normal(0, 1, (3000, len(paper.sources))), columns=paper.sources)
    errors.to_csv(tmp_path / "m.csv", index=False)
    cmd = [sys.executable, "-m", "tolalloc", "evaluate", str(paper.path)]
    proc = subprocess.Popen(
        cmd + ["--errors", str(tmp_path / "m.csv")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout.readline().startswith(b"row,x_mm")
    proc.stdout.close()  # as `head -1` does: the rest has nowhere to go
    stderr = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141  # 128 + SIGPIPE, as the shell reports it
    assert "internal error" not in stderr and "Traceback" not in stderr
