"""Sobol indices: Ishigami and linear oracles through the same analysis path, the
paper study against first-order variance shares, groups and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

import tolalloc
from tolalloc.analysis.ranking import CONSTANT_PX, sobol, sobol_indices

ISHIGAMI = {"S1": [0.313905, 0.442411, 0.0], "ST": [0.557589, 0.442411, 0.243684]}


def ishigami(u):
    x = -np.pi + 2 * np.pi * u
    y = np.sin(x[:, 0]) + 7 * np.sin(x[:, 1]) ** 2 + 0.1 * x[:, 2] ** 4 * np.sin(x[:, 0])
    return {"y": y}


def test_ishigami_through_the_same_analysis_path():
    indices, _ = sobol_indices(["x1", "x2", "x3"], None, ishigami, 2**13, seed=3)
    r = indices["y"]
    np.testing.assert_allclose(r["S1"], ISHIGAMI["S1"], atol=0.02)
    np.testing.assert_allclose(r["ST"], ISHIGAMI["ST"], atol=0.02)


def test_an_output_that_does_not_vary_is_left_out_and_the_others_ranked():
    """Ishigami beside a constant: the constant has no indices (0/0), the other keeps its
    analytic ones; with every output constant there is nothing to rank."""
    both = lambda u: ishigami(u) | {"flat": np.full(len(u), 2.5)}  # noqa: E731
    indices, _ = sobol_indices(["x1", "x2", "x3"], None, both, 2**13, seed=3)
    assert list(indices) == ["y"]
    np.testing.assert_allclose(indices["y"]["ST"], ISHIGAMI["ST"], atol=0.02)
    flat = lambda u: {"flat": np.zeros(len(u))}  # noqa: E731
    with pytest.raises(tolalloc.TolallocError, match="^no output varies over the bands; nothing"):
        sobol_indices(["x1", "x2", "x3"], None, flat, 64)


def test_rounding_noise_and_a_fixed_error_are_constant_too():
    """An output whose spread is rounding (a calibrated direction removed exactly) or a
    fixed error (its variance rounding, not zero) is not ranked: SALib ranked its noise
    as ST near 1."""
    rng = np.random.default_rng(0)
    outputs = {
        "noise": lambda u: 1e-13 * rng.standard_normal(len(u)),
        "fixed": lambda u: np.full(len(u), 0.066) + 0.066 * 1e-16 * rng.standard_normal(len(u)),
        "tiny": lambda u: 2e-9 * u[:, 0],  # above the rounding: ranked
        "edge": lambda u: np.where(u[:, 0] > 0.5, CONSTANT_PX, 0.0),  # at it: not
    }
    model = lambda u: ishigami(u) | {k: f(u) for k, f in outputs.items()}  # noqa: E731
    indices, _ = sobol_indices(["x1", "x2", "x3"], None, model, 2**10, seed=3)
    assert list(indices) == ["y", "tiny"]
    np.testing.assert_allclose(indices["tiny"]["ST"], [1, 0, 0], atol=1e-9)


def test_a_fixed_error_in_y_leaves_y_unranked(with_tolerances):
    study = with_tolerances("delta12x = 10\ndelta56x = 5\ndelta56y = { value = 2.0 }\n")
    assert sobol(study, 64, seed=1).constant == ["y"]


def test_a_study_that_moves_the_image_in_x_only_is_ranked_in_x(with_tolerances, cli):
    """Only x errors (delta12x, delta56x): y has no indices and says so; review and sobol
    once refused the study ("output 'y' does not vary")."""
    study = with_tolerances("delta12x = 10\ndelta56x = 5\n")
    result = sobol(study, 64, seed=1)
    assert result.outputs == ["x", "combined"] and result.constant == ["y"]
    assert result.to_dict()["constant"] == ["y"]
    assert set(result.to_pandas().output) == {"x", "combined"}
    r = cli("sobol", study.path, "--samples", 64)
    assert r.exit_code == 0, r.output
    assert "y: does not vary over the bands; not ranked." in " ".join(r.output.split())
    from dataclasses import replace

    from tolalloc.report.review import run_review

    quick = replace(study, allocation=replace(study.allocation, enabled=False))
    html = run_review(quick, samples=2048, sobol_samples=64, seed=0).to_html()
    assert "y does not vary over the bands: not ranked" in html


def test_not_a_power_of_two_is_refused():
    with pytest.raises(tolalloc.ParameterError, match="power of two") as info:
        sobol_indices(["a"], None, ishigami, 1000)
    assert info.value.parameter == "n"


ONE_POINT = [
    ("x_mm = [-100.0, 100.0]", "x_mm = [30.0, 30.0]"),
    ("nx = 12", "nx = 1"),
    ("y_mm = [-100.0, 100.0]", "y_mm = [-40.0, -40.0]"),
    ("ny = 11", "ny = 1"),
]


def test_linear_study_indices_are_the_variance_shares(with_tolerances):
    bands = {"delta12x": 10, "eps15y": 20, "eps12z": 10, "delta56x": 5, "eps56y": 8}
    body = "".join(f'{s} = {{ band = {t}, distribution = "uniform" }}\n' for s, t in bands.items())
    study = with_tolerances(body, replace=ONE_POINT)
    r = sobol(study, 4096, seed=1, point=(30.0, -40.0))
    J = tolalloc.jacobian_px(study)[0, 0]
    a = np.array([J[study.sources.index(s)] for s in bands])
    t = np.array(list(bands.values()), dtype=float)
    share = (a * t) ** 2 / ((a * t) ** 2).sum()  # uniform variance t^2/3 cancels
    df = r.to_pandas().query("output == 'x'").set_index("name")
    for s, want in zip(bands, share, strict=True):
        assert df.loc[s, "S1"] == pytest.approx(want, abs=0.02), s
        assert df.loc[s, "ST"] == pytest.approx(want, abs=0.02), s


MIXED = {  # constant rail sources and mixed distributions, so the mapping matters
    "uniform": ["eps15y", "delta12y", "eps56x", "delta23sx"],
    "triangular": ["eps56y", "delta15x"],
    "normal": ["eps15x", "delta56y", "eps23sz", "delta34x", "eps12z", "delta15y", "eps34z"],
}
SIGMA = {"uniform": 1 / np.sqrt(3), "triangular": 1 / np.sqrt(6), "normal": 1 / 3}


def mixed_study(with_tolerances):
    body = "".join(
        f'{s} = {{ band = 10, distribution = "{dist}" }}\n'
        for dist, names in MIXED.items()
        for s in names
    )
    return with_tolerances(body)


def first_order_shares(study, point_index, sigma_of):
    J = tolalloc.jacobian_px(study)[:, point_index]  # (2, S)
    sigma = np.zeros(len(study.sources))
    for dist, names in MIXED.items():
        for s in names:
            sigma[study.sources.index(s)] = 10 * sigma_of[dist]
    v = (J * sigma) ** 2
    return v / v.sum(axis=1, keepdims=True)


@pytest.mark.parametrize("direction", ["x", "y"])
def test_paper_study_at_one_point_agrees_with_first_order_shares(with_tolerances, direction):
    study = mixed_study(with_tolerances)
    point = (100.0, 100.0)
    k = int(np.argmin(np.hypot(*(study.field_mm - point).T)))
    d = "xy".index(direction)
    shares = first_order_shares(study, k, SIGMA)[d]
    r = (
        sobol(study, 4096, seed=2, point=point)
        .to_pandas()
        .query("output == @direction")
        .set_index("name")
    )
    big = [s for i, s in enumerate(study.sources) if shares[i] > 0.01]
    assert len(big) >= 4
    for s in big:
        assert r.loc[s, "S1"] == pytest.approx(shares[study.sources.index(s)], abs=0.015), s
    for a in big:
        for b in big:
            if shares[study.sources.index(a)] - shares[study.sources.index(b)] > 0.03:
                assert r.loc[a, "S1"] > r.loc[b, "S1"], (a, b)
    # The test has power: a uniform band taken as +-3 sigma would move a big share a lot.
    wrong = first_order_shares(study, k, SIGMA | {"uniform": 1 / 3})[d]
    assert (
        max(abs(wrong[study.sources.index(s)] - shares[study.sources.index(s)]) for s in big) > 0.05
    )


def test_profiles_form_one_group_and_joints_group(paper):
    by_source = sobol(paper, 64, seed=0).to_pandas()
    names = set(by_source.name)
    assert "delta23sy" in names and not any("." in n for n in names)
    assert len(names) == len(paper.tolerances)
    by_joint = sobol(paper, 64, seed=0, groups="joint").to_pandas()
    assert set(by_joint.name) == {j.name for j in paper.chain.joints}
    assert set(by_joint.output) == {"x", "y", "combined"}


def test_same_seed_same_indices(paper):
    a = sobol(paper, 64, seed=5).to_pandas()
    b = sobol(paper, 64, seed=5, workers=1).to_pandas()
    np.testing.assert_array_equal(
        a[["S1", "S1_conf", "ST", "ST_conf"]], b[["S1", "S1_conf", "ST", "ST_conf"]]
    )


def test_sobol_json_and_second_order(cli, paper):
    result = cli("sobol", paper.path, "--samples", "64", "--second-order", "--json")
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert out["output"] == ["x", "y", "combined"]
    assert {"name", "S1", "S1_conf", "ST", "ST_conf", "output"} <= set(out["indices"][0])
    assert len(out["indices"]) == 3 * len(paper.tolerances)
    assert out["evaluations"] == 64 * (2 * len(paper.tolerances) + 2)
    assert {"a", "b", "S2", "S2_conf"} <= set(out["second_order"][0])


def test_intervals_covering_zero_are_marked_not_clipped(with_tolerances):
    """A source with no effect on x gets an estimate near zero, kept as it is."""
    study = with_tolerances("delta12x = 10\ndelta12y = 10\n", replace=ONE_POINT)
    df = sobol(study, 256, seed=0, point=(30.0, -40.0)).to_pandas().set_index(["output", "name"])
    assert bool(df.loc[("x", "delta12y"), "ST_zero"])
    assert not bool(df.loc[("x", "delta12x"), "ST_zero"])


def test_sobol_terminal_table_and_plot(cli, paper):
    result = cli("sobol", paper.path, "--samples", "64")
    assert result.exit_code == 0 and "eps56y" in result.output and "~ 0" in result.output
    fig = sobol(paper, 64).plot()
    assert len(fig.axes) == 3


@pytest.mark.parametrize(
    "args, message",
    [
        (["--samples", "1000"], "power of two"),
        (["--samples", "0"], "power of two"),
        (["--groups", "body"], "--groups"),
        (["--point", "1,2"], "not a field point"),
        (["--point", "abc"], "X_MM,Y_MM"),
    ],
)
def test_sobol_bad_options(cli, paper, args, message):
    result = cli("sobol", paper.path, *args)
    assert result.exit_code == 2 and message in result.output and "Traceback" not in result.output


def test_sobol_no_tolerances(cli, paper_text, write_study):
    path = write_study(paper_text.split("[tolerances]")[0] + "[tolerances]\n")
    result = cli("sobol", path, "--samples", "64")
    assert result.exit_code == 2 and "no tolerances to vary" in result.output


@pytest.mark.parametrize("name", ["line_scan_paper", "line_scan_paper_calibrated"])
@pytest.mark.parametrize("concurrent", [1, 2])
def test_the_memory_a_refusal_quotes_is_enough(name, concurrent):
    """The quoted minimum was rounded down (344 MiB refused with "needs at least 344 MiB"),
    the check ran for one block where the run then took two, and a calibrated study was
    quoted a block's need, not the whole field's."""
    import re

    from conftest import ROOT

    from tolalloc.analysis.ranking import check_sobol
    from tolalloc.errors import ParameterError

    study = tolalloc.load_study(ROOT / "studies" / f"{name}.toml")
    with pytest.raises(ParameterError) as info:
        check_sobol(study, 64, max_memory="300M", concurrent=concurrent)
    mib = float(re.search(r"needs at least ([\d.]+) MiB", str(info.value))[1])
    check_sobol(study, 64, max_memory=f"{mib}M", concurrent=concurrent)  # enough
    with pytest.raises(ParameterError):
        check_sobol(study, 64, max_memory=f"{mib - 1}M", concurrent=concurrent)
