"""Benchmark of the error model against its limits, measured in one run.

    python -m tolalloc.bench [--quick] [--json]

- ``exact_per_s``: the exact model (fused kernel), sample-points per second on
  the paper study's 12 x 11 field, errors constant along the rail;
- ``loop_per_s``: the straightforward implementation an engineer would write,
  a Python loop over machines and points with 4x4 numpy products;
- ``linear_per_s``: the first-order model as one matrix product;
- ``exact_profiles_per_s``: the exact model with the study's rail profiles
  (Newton crossing), as the Monte Carlo engine runs it;
- ``sampling_per_s``: machines per second drawn from the bands (distributions
  and rail profiles scaled into their bands), one 2048-machine block at a time;
- ``ratio_profiles_exact``: the profile path's rate over the closed form's on the same
  machines, timed alternately in a child process whose allocator reuses freed memory
  (target >= 0.25);
- ``compile_s``: the first ``simulate`` in a clean numba cache minus the same warm (target < 8);
- ``allocate_s``, ``allocate_cpk133_s``: warm wall times of the default allocation and of one
  at 99.9937 % yield (Cpk 1.33) at 2 px (target < 60), each with its status;
- ``simulate_1e6_peak_mb``: peak memory of a 10^6-machine ``simulate`` (child process);
- ``sobol_n4096_s``, ``review_s``: wall times of a Sobol run (N = 2^12) and of ``review``;
- ``review_compute_s``: warm wall time of the review's analyses alone (``run_review`` in
  this process: no imports, no HTML; target < 4);
- ``calibrated_mc_evals_per_s``, ``raw_mc_evals_per_s``, ``ratio_calibrated_mc``: one Monte
  Carlo block of the calibrated paper study (every machine at the target and at the judged
  points, counted together) and of the raw one (the field), model evaluations per second,
  timed alternately in the same run; the ratio's target is >= 0.8;
- ``sensitivity_1e6_points_peak_mb``, ``simulate_2048_1e6_points_peak_mb``,
  ``evaluate_json_1e5_peak_mb`` (and their ``_s``): peak memory of ``sensitivity`` and of
  ``simulate --samples 2048`` on a 10^6-point field, and of ``evaluate --json`` of 10^5
  machines on the paper field to /dev/null, each a child process with ``--max-memory 1G``
  (target < 1024 MB each; skipped by ``--quick``: minutes each).

Exact and linear are timed alternately and the best of each is kept, so a
drift of this machine's speed shifts both. ``--quick`` skips the three long
runs (their keys are null) and finishes in well under 50 s.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tolalloc import studies
from tolalloc.model.transforms import rotation_xyz
from tolalloc.study.loader import Study, load_study

# Package data (tolalloc.studies), so that an installed wheel benchmarks too.
PAPER = studies.path("line_scan_paper")


def plain_loop(study: Study, errors: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Image errors, one machine and one point at a time, with 4x4 numpy products."""
    joints, cam = study.chain.joints, study.camera
    n_obj = len(study.chain.object)

    def matrices(e):
        out = []
        for k, joint in enumerate(joints):
            E = np.eye(4)
            E[:3, :3] = rotation_xyz(e[6 * k + 3 : 6 * k + 6])
            E[:3, 3] = e[6 * k : 6 * k + 3]
            T = np.eye(4)
            T[:3, 3] = joint.offset_mm
            out.append((T, E, joint.prismatic))
        return out

    def camera_point(mats, p, q):
        branches = []
        for part in (mats[:n_obj], mats[n_obj:]):
            M = np.eye(4)
            for T, E, prismatic in part:
                M = M @ T
                if prismatic:
                    S = np.eye(4)
                    S[0, 3] = q
                    M = M @ S
                M = M @ E
            branches.append(M)
        return np.linalg.inv(branches[1]) @ branches[0] @ p

    def image(mats, x, y):
        p = np.array([x, y, 0.0, 1.0])
        c0, c1 = camera_point(mats, p, 0.0), camera_point(mats, p, 1.0)
        q = -c0[0] / (c1[0] - c0[0])
        c = camera_point(mats, p, q)
        u = c[1] / (c[2] + cam.focal_length_mm)
        return q, cam.focal_length_mm * (u + cam.k1 * u**3)

    nominal = matrices(np.zeros(len(study.sources)))
    ideal = [image(nominal, x, y) for x, y in points]
    slope = image(nominal, 1.0, 0.0)[0] - image(nominal, 0.0, 0.0)[0]  # d q / d x
    out = np.empty((len(errors), len(points), 2))
    for i, e in enumerate(errors):
        mats = matrices(e)
        for j, (x, y) in enumerate(points):
            q, yi = image(mats, x, y)
            out[i, j] = (q - ideal[j][0]) / slope, yi - ideal[j][1]
    return out


def _errors(study, n, seed=0):
    scale = np.where(np.array(study.kinds) == "linear", 0.01, 5e-5)
    return np.random.default_rng(seed).normal(size=(n, len(study.sources))) * scale


def _best(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def model_rates(study: Study, quick: bool) -> dict:
    P, model = study.field_mm, study.model
    n = 10_000
    E = _errors(study, n)
    J = model.jacobian(P).reshape(-1, len(study.sources))
    model.image_error(E[:10], P)  # compile or load the kernel
    exact, linear = [], []
    for _ in range(5 if quick else 15):
        exact.append(_best(lambda: model.image_error(E, P), 1))
        linear.append(_best(lambda: E @ J.T, 1))
    loop_n = 8 if quick else 40
    loop = _best(lambda: plain_loop(study, E[:loop_n], P), 1)
    check = plain_loop(study, E[:3], P)
    ex, ey = model.image_error(E[:3], P)
    agreement = float(max(np.abs(check[..., 0] - ex).max(), np.abs(check[..., 1] - ey).max()))
    m = len(P)
    return {
        "exact_per_s": n * m / min(exact),
        "loop_per_s": loop_n * m / loop,
        "linear_per_s": n * m / min(linear),
        "loop_vs_exact_max_diff_mm": agreement,
    }


def profile_rates(study: Study) -> dict:
    """Sampling (machines per second) and the exact model with rail profiles
    (sample-points per second), on one Monte Carlo block."""
    from tolalloc.analysis.montecarlo import BLOCK_SIZE, pixel_errors
    from tolalloc.analysis.sampling import space_for

    space = space_for(study)
    u = np.random.default_rng(1).random((BLOCK_SIZE, space.dimension))
    machines = space.map(u)
    sampling = _best(lambda: space.map(u), 3)
    model = _best(lambda: pixel_errors(study, machines), 3)
    return {
        "exact_profiles_per_s": BLOCK_SIZE * len(study.field_mm) / model,
        "sampling_per_s": BLOCK_SIZE / sampling,
    }


def _child(args):
    """Wall time and peak RSS (MB) of a tolalloc command in a child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "tolalloc", *args], capture_output=True, text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr)
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return wall, max(peak, before) / 1024.0, proc.stdout


#: The allocator of the ratio's child process keeps freed arrays up to 32 MB for reuse
#: (glibc's largest mmap threshold) instead of mapping fresh pages for each: a fresh
#: mapping's page faults cost the closed form more than its arithmetic, so whether a run
#: paid them (it depended on what had run before in the process) swung the ratio 2x.
STEADY_MALLOC = {"MALLOC_MMAP_THRESHOLD_": str(2**25), "MALLOC_TRIM_THRESHOLD_": str(2**26)}


def profile_vs_exact(study_path: Path, quick: bool) -> dict:
    """The profile path against the closed form on the same machines, timed alternately.

    In a child process whose allocator reuses freed memory (:data:`STEADY_MALLOC`),
    as a long run's blocks do: both kernels at their steady speed, whatever ran before.
    """
    code = (
        "import json, sys; from tolalloc import bench; "
        "print(json.dumps(bench._profile_vs_exact(sys.argv[1], sys.argv[2] == '1')))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(study_path), "1" if quick else "0"],
        capture_output=True,
        text=True,
        env=dict(os.environ, **STEADY_MALLOC),
    )
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr)
    return json.loads(proc.stdout)


def _profile_vs_exact(study_path: str, quick: bool) -> dict:
    """10^4 machines drawn from the study's bands (rail profiles included) over its
    field; the closed form gets the same error vectors with the rail held
    constant. The best of each is kept, so drift in this machine's speed hits both."""
    from tolalloc.analysis.sampling import space_for

    study = load_study(Path(study_path))
    P, model = study.field_mm, study.model
    n = 10_000
    space = space_for(study)
    machines = space.map(np.random.default_rng(2).random((n, space.dimension)))
    model.image_error(machines.errors[:10], P)  # compile or load both kernels
    model.image_error(machines.errors, P, machines.rail)
    closed, profile = [], []
    for _ in range(5 if quick else 9):
        closed.append(_best(lambda: model.image_error(machines.errors, P), 1))
        profile.append(_best(lambda: model.image_error(machines.errors, P, machines.rail), 1))
    m = len(P)
    return {
        "exact_closed_form_per_s": n * m / min(closed),
        "exact_profiles_kernel_per_s": n * m / min(profile),
        "ratio_profiles_exact": min(closed) / min(profile),
    }


def compile_seconds(study_path: Path) -> float:
    """First ``simulate`` in a clean numba cache minus the same command warm, s of wall time."""
    args = ["simulate", str(study_path), "--samples", "2048", "--json"]
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)

        def wall():
            t = time.perf_counter()
            proc = subprocess.run(
                [sys.executable, "-m", "tolalloc", *args], capture_output=True, text=True, env=env
            )
            if proc.returncode != 0:
                raise RuntimeError(proc.stderr)
            return time.perf_counter() - t

        cold = wall()
        warm = min(wall(), wall())
    return cold - warm


def allocation_times(study: Study) -> dict:
    """Warm wall time of the default allocation, and of 99.9937 % yield (Cpk 1.33) at 2 px,
    each with its status (a target is met only when the allocation verified)."""
    from tolalloc.analysis.allocation import allocate
    from tolalloc.analysis.montecarlo import simulate

    simulate(study, 2048, seed=0)  # compile or load the kernel outside the timing
    out = {}
    for key, kw in (
        ("allocate_s", {}),
        ("allocate_cpk133_s", {"budget_x": 2.0, "budget_y": 2.0, "yield_target": 0.999937}),
    ):
        t = time.perf_counter()
        result = allocate(study, **kw)
        out[key] = time.perf_counter() - t
        out[key.replace("_s", "_status")] = result.status
        out[key.replace("_s", "_machines")] = sum(a.samples for a in result.attempts)
    return out


def calibrated_rates(quick: bool) -> dict:
    """The calibrated Monte Carlo's rate against the raw one's, model evaluations per second.

    Monte Carlo blocks (:func:`~tolalloc.analysis.montecarlo.simulate_block`, this
    process) of the calibrated paper study and of the raw paper study, the same
    machines, timed alternately and the best of each kept. Each rate counts the
    points its block runs through the model: the calibrated one its target, field
    and measured lengths' ends (:func:`~tolalloc.analysis.calibration.correction_for`),
    the raw one its field. The raw timing runs as many blocks as make about the
    same work, so that both take about as long: a best of short runs would
    favour the shorter one on a loaded machine.
    """
    from tolalloc.analysis.calibration import correction_for
    from tolalloc.analysis.montecarlo import BLOCK_SIZE, simulate_block
    from tolalloc.analysis.sampling import space_for

    calibrated = load_study(studies.path("line_scan_paper_calibrated"))
    raw = load_study(PAPER)
    fit = correction_for(calibrated)
    points = {
        "calibrated": len(fit.target.points) + len(fit.judged.points),
        "raw": len(raw.field_mm),
    }
    runs = {"calibrated": calibrated, "raw": raw}
    spaces = {k: space_for(s) for k, s in runs.items()}
    for k, s in runs.items():  # compile or load the kernels, build the correction
        simulate_block(s, spaces[k], 0, 0, 64)
    blocks = {"calibrated": 1, "raw": max(1, round(points["calibrated"] / points["raw"]))}
    times = {k: [] for k in runs}
    for _ in range(3 if quick else 7):
        for k, s in runs.items():
            t = time.perf_counter()
            for b in range(blocks[k]):
                simulate_block(s, spaces[k], 0, b, BLOCK_SIZE)
            times[k].append(time.perf_counter() - t)
    rate = {k: blocks[k] * BLOCK_SIZE * points[k] / min(times[k]) for k in runs}
    return {
        "calibrated_mc_evals_per_s": rate["calibrated"],
        "raw_mc_evals_per_s": rate["raw"],
        "ratio_calibrated_mc": rate["calibrated"] / rate["raw"],
    }


def _peak_child(args, cwd=None) -> tuple[float, float]:
    """Wall time (s) and peak RSS (MB) of one tolalloc command in a child process, its
    output to /dev/null; the child's own rusage (``os.wait4``), not the largest child's."""
    t = time.perf_counter()
    with open(os.devnull, "w") as null:
        proc = subprocess.Popen(
            [sys.executable, "-m", "tolalloc", *args], stdout=null, stderr=subprocess.PIPE,
            cwd=cwd,
        )  # fmt: skip
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        stderr = proc.stderr.read().decode()
        proc.stderr.close()
    if proc.returncode != 0:
        raise RuntimeError(stderr)
    return time.perf_counter() - t, usage.ru_maxrss / 1024.0


#: The memory limit the large-input runs are given (``--max-memory``); each must stay below.
LARGE_LIMIT = "1G"


def large_inputs_peaks(study_path: Path = PAPER) -> dict:
    """Peak memory (MB) and wall time (s) of three large inputs, each in a child process
    with ``--max-memory 1G``: ``sensitivity`` and ``simulate --samples 2048`` on the
    study's machine with a 1000 x 1000 field (10^6 points), and ``evaluate --json`` of
    10^5 machines (normal errors of 3 um / arcsec on twelve sources) on its own field,
    written to /dev/null."""
    import re

    text = Path(study_path).read_text()
    text, count = re.subn(r"(?m)^nx = \d+$", "nx = 1000", text, count=1)
    text, count2 = re.subn(r"(?m)^ny = \d+$", "ny = 1000", text, count=1)
    if count != 1 or count2 != 1:
        raise RuntimeError(f"{study_path}: no [field] nx, ny to enlarge")
    study = load_study(study_path)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        big = Path(tmp) / "field_1e6.toml"
        big.write_text(text)
        limit = ["--max-memory", LARGE_LIMIT]
        runs = {
            "sensitivity_1e6_points": ["sensitivity", str(big), "--json", *limit],
            "simulate_2048_1e6_points": [
                "simulate", str(big), "--samples", "2048", "--json", *limit
            ],
        }  # fmt: skip
        rng = np.random.default_rng(0)
        names = [s for s in study.sources if not s.startswith("delta23s")][:12]
        errors = Path(tmp) / "errors.csv"
        with errors.open("w") as f:
            f.write(",".join(names) + "\n")
            for _ in range(10):
                np.savetxt(f, rng.normal(0.0, 3.0, (10_000, len(names))), "%.6g", ",")
        runs["evaluate_json_1e5"] = [
            "evaluate", str(study_path), "--errors", str(errors), "--json", *limit
        ]  # fmt: skip
        for key, args in runs.items():
            out[f"{key}_s"], out[f"{key}_peak_mb"] = _peak_child(args, cwd=tmp)
    return out


def review_compute_seconds(study: Study) -> float:
    """Wall time of the review's analyses (``run_review``), warm: no imports, no HTML.

    Run after the other timings in this process, so that every kernel is loaded.
    """
    from tolalloc.report.review import run_review

    t = time.perf_counter()
    run_review(study)
    return time.perf_counter() - t


def run(quick: bool = False, study_path: Path = PAPER) -> dict:
    from tolalloc.analysis.ranking import sobol

    study = load_study(study_path)
    out = {"quick": quick, "study": str(study_path), "field_points": len(study.field_mm)}
    out |= model_rates(study, quick)
    out |= profile_rates(study)
    out |= profile_vs_exact(study_path, quick)
    out |= calibrated_rates(quick)
    out["ratio_exact_loop"] = out["exact_per_s"] / out["loop_per_s"]
    out["ratio_exact_linear"] = out["exact_per_s"] / out["linear_per_s"]
    out |= {
        "simulate_1e6_peak_mb": None,
        "simulate_1e6_s": None,
        "sobol_n4096_s": None,
        "sobol_n4096_model_s": None,
        "review_s": None,
        "review_compute_s": None,
        "compile_s": None,
        "allocate_s": None,
        "allocate_cpk133_s": None,
    }
    large = ("sensitivity_1e6_points", "simulate_2048_1e6_points", "evaluate_json_1e5")
    out |= {f"{k}_{u}": None for k in large for u in ("peak_mb", "s")}
    if quick:
        out["skipped"] = [
            "simulate_1e6_peak_mb",
            "sobol_n4096_s",
            "review_s",
            "review_compute_s",
            "compile_s",
            "allocate_s",
            "allocate_cpk133_s",
        ]
        out["skipped"] += [f"{k}_peak_mb" for k in large]  # minutes each
        return out
    out["compile_s"] = compile_seconds(study_path)
    out |= allocation_times(study)
    wall, peak, _ = _child(["simulate", str(study_path), "--samples", "1000000", "--json"])
    out["simulate_1e6_s"], out["simulate_1e6_peak_mb"] = wall, peak
    t = time.perf_counter()
    result = sobol(study, 4096)
    out["sobol_n4096_s"] = time.perf_counter() - t
    out["sobol_n4096_model_s"] = result.timing["model_s"]
    with tempfile.TemporaryDirectory() as tmp:
        out["review_s"] = _child(["review", str(study_path), "-o", str(Path(tmp) / "r.html")])[0]
    out["review_compute_s"] = review_compute_seconds(study)
    out |= large_inputs_peaks(study_path)
    return out


TARGETS = {
    "ratio_exact_loop": (">=", 300),
    "ratio_exact_linear": (">=", 0.3),
    "simulate_1e6_peak_mb": ("<", 1024),
    "ratio_profiles_exact": (">=", 0.25),
    "compile_s": ("<", 8.0),
    "allocate_cpk133_s": ("<", 60),
    "review_s": ("<", 8.0),
    "review_compute_s": ("<", 4.0),
    "simulate_1e6_s": ("<", 10.0),
    "ratio_calibrated_mc": (">=", 0.8),
    "sensitivity_1e6_points_peak_mb": ("<", 1024),
    "simulate_2048_1e6_points_peak_mb": ("<", 1024),
    "evaluate_json_1e5_peak_mb": ("<", 1024),
}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m tolalloc.bench", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--quick", action="store_true", help="skip the long runs (under 50 s)")
    parser.add_argument("--json", action="store_true", help="print JSON only")
    args = parser.parse_args(argv)
    result = run(args.quick)
    if args.json:
        print(json.dumps(result, indent=2))
        return
    for key, value in result.items():
        target = TARGETS.get(key)
        note = ""
        if target and value is not None:
            ok = value >= target[1] if target[0] == ">=" else value < target[1]
            note = f"   target {target[0]} {target[1]}: {'met' if ok else 'MISSED'}"
        shown = f"{value:.4g}" if isinstance(value, float) else value
        print(f"{key:24s} {shown}{note}")


if __name__ == "__main__":
    main()
