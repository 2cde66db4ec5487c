"""Stacks against independent expectations, written to kill mutants of
``tolalloc/analysis/stacks.py`` (issue 11, "tests that cannot tell").

Every expected number is built here: the raw stacks from the Jacobian with
numpy, the calibrated ones from a least-squares hat matrix ``B pinv(A)`` of
our own design matrices, the memory runs and the target's bytes by hand count.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

import tolalloc
from tolalloc.analysis.stacks import (
    MAX_SURROGATE_POINTS,
    calibrated_runs,
    calibrated_stacks,
    check_surrogate_size,
    stacks,
    target_bytes,
)
from tolalloc.errors import ParameterError, StudyError

MIB = 2**20
#: Bytes before any point of a first-order run (sensitivity.JACOBIAN_BASE), by hand.
BASE = 320 * MIB
#: Four sources with Jacobians that vary over the field, one with a mean shift.
BODY = (
    "delta12x = { band = 10, shift = 2 }\neps12z = 20\neps56x = 30\n"
    'delta56z = 20\neps15x = { band = 20, distribution = "uniform" }\n'
)
#: Half-bands and actual means of BODY's sources (symmetric distributions).
HALF = {"delta12x": 10.0, "eps12z": 20.0, "eps56x": 30.0, "delta56z": 20.0, "eps15x": 20.0}
MEAN = {"delta12x": 2.0}
FIELD = [(-80.0, -70.0), (-20.0, 35.0), (10.0, -5.0), (55.0, 60.0), (90.0, -90.0)]
TARGET = [(x, y) for x in (-95.0, -40.0, 15.0, 70.0, 97.5) for y in (-85.0, -10.0, 50.0, 88.0)]
ENDS = [(-60.0, 0.0), (72.5, 0.0)]  # one measured length, along x
NOISE = (0.05, 0.08)  # target noise, x and y px


def study_from(paper_text, write_study, body, points, extra="", name="s.toml"):
    """The paper machine with ``body`` as its tolerances, ``points`` as its field."""
    field = "[field]\npoints = [" + ", ".join(f"[{x}, {y}]" for x, y in points) + "]\n"
    text, count = re.subn(r"\[field\].*?(?=\n\[)", field, paper_text, count=1, flags=re.S)
    assert count == 1
    text = text.split("[tolerances]")[0] + "[tolerances]\n" + body + extra
    return tolalloc.load_study(write_study(text, name))


def calibrated(paper_text, write_study, model):
    pts = ", ".join(f"[{x}, {y}]" for x, y in TARGET)
    extra = (
        f'\n[calibration]\nmodel = "{model}"\ntarget = {{ points = [{pts}] }}\n'
        f"target_noise_px = [{NOISE[0]}, {NOISE[1]}]\n"
        f'\n[[measurand]]\nname = "span"\npoints = [[{ENDS[0][0]}, {ENDS[0][1]}], '
        f"[{ENDS[1][0]}, {ENDS[1][1]}]]\n"
    )
    return study_from(paper_text, write_study, BODY, FIELD, extra, f"{model}.toml")


def bands(study):
    """Half-bands t (S,) and means mu (S,) over the study's sources, from BODY by hand."""
    t = np.array([HALF.get(s, 0.0) for s in study.sources])
    mu = np.array([MEAN.get(s, 0.0) for s in study.sources])
    return t, mu


# ----------------------------------------------------------------- raw stacks


def test_raw_stacks_are_the_hand_sums_over_the_jacobian(paper_text, write_study):
    """WC = |J mu| + sum |J| t, RSS = |J mu| + sqrt(sum (J t)^2), Bender 1.5 times the root,
    at more points than the study's field (one point): the runs cover the points asked."""
    study = study_from(paper_text, write_study, BODY, [(0.0, 0.0)])
    P = np.array(FIELD)
    J = tolalloc.jacobian_px(study, P)  # (2, m, S)
    t, mu = bands(study)
    shift = np.abs(J @ mu)
    root = np.sqrt(((J * t) ** 2).sum(axis=-1))
    got = stacks(study, P)
    assert got["wc_px"].shape == (2, len(P))
    np.testing.assert_allclose(got["wc_px"], shift + np.abs(J) @ t, rtol=1e-12)
    np.testing.assert_allclose(got["rss_px"], shift + root, rtol=1e-12)
    np.testing.assert_allclose(got["bender_px"], shift + 1.5 * root, rtol=1e-12)


def test_raw_stacks_check_their_arguments(paper_text, write_study):
    study = study_from(paper_text, write_study, BODY, [(0.0, 0.0)])
    with pytest.raises(ParameterError) as exc:
        stacks(study, np.zeros((2, 3)))
    assert exc.value.parameter == "points"
    # 200 MiB is a valid limit but below the 320 MiB a Jacobian run needs before any point.
    with pytest.raises(ParameterError) as exc:
        stacks(study, max_memory="200M")
    assert exc.value.parameter == "max_memory" and "first-order sensitivities" in str(exc.value)


# ----------------------------------------------------------------- calibrated stacks


def image(study, points):
    """Ideal image (x object mm, y image mm), (m, 2), straight from the model."""
    x, y = study.model.image(np.zeros((1, len(study.sources))), np.asarray(points, float))
    return np.column_stack([x[0], y[0]])


def hat(study, model, judged):
    """Per-direction least-squares transfer B pinv(A), (mj, mt): constants, or 1, x, y."""
    if model == "offset":
        return np.ones((len(judged), 1)) @ np.linalg.pinv(np.ones((len(TARGET), 1)))
    A = np.column_stack([np.ones(len(TARGET)), image(study, TARGET)])
    B = np.column_stack([np.ones(len(judged)), image(study, judged)])
    return B @ np.linalg.pinv(A)


def residual(study, model, judged):
    """Residual Jacobian (2, mj, S) px/unit and noise variance (2, mj) px^2 at ``judged``."""
    G = hat(study, model, judged)
    J_F, J_T = tolalloc.jacobian_px(study, judged), tolalloc.jacobian_px(study, TARGET)
    R = np.stack([J_F[d] - G @ J_T[d] for d in range(2)])
    noise = np.stack([NOISE[d] ** 2 * (G**2).sum(axis=1) for d in range(2)])
    return R, noise, G


@pytest.mark.parametrize("model", ["offset", "affine"])
def test_calibrated_stacks_are_the_hat_matrix_residual(paper_text, write_study, model):
    """The stacks of J_F - B pinv(A) J_T, the target noise at 2 sigma (coverage 2)."""
    study = calibrated(paper_text, write_study, model)
    R, noise, _ = residual(study, model, FIELD)
    t, mu = bands(study)
    c = 2.0
    shift = np.abs(R @ mu)
    root = np.sqrt(((R * t) ** 2).sum(axis=-1) + c**2 * noise)
    got = calibrated_stacks(study, coverage=c)  # one run: the default limit
    assert set(got) == {"wc_px", "rss_px", "bender_px", "length_rss_um"}
    np.testing.assert_allclose(got["wc_px"], shift + np.abs(R) @ t + c * np.sqrt(noise), rtol=1e-9)
    np.testing.assert_allclose(got["rss_px"], shift + root, rtol=1e-9)
    np.testing.assert_allclose(got["bender_px"], shift + 1.5 * root, rtol=1e-9)
    # The measured length along x: u . (e2 - e1) = e_x(end) - e_x(start), object mm.
    Rl, _, G = residual(study, model, ENDS)
    pitch = study.camera.scan_pitch_mm
    L = (Rl[0, 1] - Rl[0, 0]) * pitch
    var = (NOISE[0] * pitch) ** 2 * ((G[1] - G[0]) ** 2).sum()  # cancels for an offset
    expected = 1e3 * (abs(L @ mu) + np.sqrt(((L * t) ** 2).sum() + c**2 * var))
    np.testing.assert_allclose(got["length_rss_um"], [expected], rtol=1e-9)
    assert (var > 0) == (model == "affine")


def test_calibrated_stacks_without_measurands_have_no_lengths(paper_text, write_study):
    pts = ", ".join(f"[{x}, {y}]" for x, y in TARGET)
    extra = f'\n[calibration]\nmodel = "offset"\ntarget = {{ points = [{pts}] }}\n'
    study = study_from(paper_text, write_study, BODY, FIELD, extra)
    got = calibrated_stacks(study)
    assert got["length_rss_um"].shape == (0,) and got["wc_px"].shape == (2, len(FIELD))


# ----------------------------------------------------------------- memory: runs and target


def test_target_bytes_by_hand(paper_text, write_study, paper):
    """3 copies of the (2 mt)^2 float64 fit; nothing without a fit (the target is
    still the field's cell centres then, so a formula applied to it would not be 0)."""
    study = calibrated(paper_text, write_study, "affine")
    assert target_bytes(study) == 3 * 8 * (2 * 20) ** 2
    assert len(paper.calibration.target_mm) > 0 and target_bytes(paper) == 0


@pytest.mark.parametrize("run", [64, 70, 333])
def test_calibrated_runs_by_hand_count(paper_text, write_study, run):
    """b = (limit - base - 64 m) // (160 (S + 8 T)), base = 320 MiB + the target's bytes:
    a limit of exactly ``run`` points' work gives runs of ``run`` points."""
    points = [(x, y) for x in np.linspace(-90, 90, 20) for y in np.linspace(-90, 90, 20)]
    pts = ", ".join(f"[{x}, {y}]" for x, y in TARGET)
    extra = f'\n[calibration]\nmodel = "affine"\ntarget = {{ points = [{pts}] }}\n'
    study = study_from(paper_text, write_study, BODY, points, extra)
    m, S, T = 400, len(study.sources), 5
    assert len(study.tolerances) == T
    work = 160 * (S + 8 * T)
    limit = BASE + 3 * 8 * (2 * 20) ** 2 + 64 * m + run * work
    runs = calibrated_runs(study, limit)
    assert [(r.start, r.stop) for r in runs] == [(a, min(a + run, m)) for a in range(0, m, run)]
    with pytest.raises(ParameterError) as exc:  # one byte short of 64 points
        calibrated_runs(study, BASE + 3 * 8 * 40**2 + 64 * m + 64 * work - 1)
    assert exc.value.parameter == "max_memory"
    assert "the calibrated first order (target of 20 points) over 400 field points" in str(
        exc.value
    )


def test_calibrated_limits_are_checked_under_their_name(paper_text, write_study):
    study = calibrated(paper_text, write_study, "offset")
    for call in (calibrated_runs, lambda s, mm: calibrated_stacks(s, max_memory=mm)):
        for bad in ("lots", "200M"):  # not a size; a size below a run's base
            with pytest.raises(ParameterError) as exc:
                call(study, bad)
            assert exc.value.parameter == "max_memory", bad


# ----------------------------------------------------------------- surrogate size


def test_surrogate_size_limit_by_hand(paper):
    """At most 10 000 points (20 000 cones); one more is refused with both counts."""
    assert MAX_SURROGATE_POINTS == 10_000
    check_surrogate_size(dataclasses.replace(paper, field_mm=np.zeros((10_000, 2))))
    with pytest.raises(StudyError) as exc:
        check_surrogate_size(dataclasses.replace(paper, field_mm=np.zeros((10_001, 2))))
    assert exc.value.key == "[field]" and exc.value.path == str(paper.path)
    assert exc.value.detail == (
        "the allocation's surrogate has a constraint per field point and direction: "
        "10001 field points would need 20002 cones, at most 10000 points (20000 cones) "
        "are allowed; allocate on a coarser grid and check the result with simulate on "
        "this field"
    )
