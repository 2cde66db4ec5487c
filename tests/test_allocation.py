"""Allocation oracles: closed-form Lagrange allocations, monotone cost, locking at
the optimum, independent verification; revisions, diff and infeasible budgets."""

from __future__ import annotations

import json

import numpy as np
import pytest

import tolalloc
from tolalloc.analysis.allocation import Stackup, Surrogate, allocate, round_down, sweep
from tolalloc.study.revisions import next_revision

ONE_POINT = [
    ("x_mm = [-100.0, 100.0]", "x_mm = [30.0, 30.0]"),
    ("nx = 11", "nx = 1"),
    ("y_mm = [-100.0, 100.0]", "y_mm = [-40.0, -40.0]"),
    ("ny = 11", "ny = 1"),
]
B_COST = {"delta12x": 1.0, "delta56x": 3.0, "eps15y": 8.0, "eps12z": 2.0, "eps56y": 0.5}


def linear_study(with_tolerances, model, k, locked=None, name="study.toml"):
    body = ""
    for s, b in B_COST.items():
        band, lock = (locked[s], ", lock = true") if locked and s in locked else (10, "")
        body += (
            f"{s} = {{ band = {band}, min = 0.001, max = 10000, "
            f'cost = {{ model = "{model}", B = {b}, k = {k} }}{lock} }}\n'
        )
    return with_tolerances(body, name, replace=ONE_POINT)


def closed_form(study, method, k, budget):
    J = tolalloc.jacobian_px(study)[0, 0]
    a = np.array([abs(J[study.sources.index(s)]) for s in B_COST])
    B = np.array(list(B_COST.values()))
    if method == "wc":
        shape = (B / a) ** (1 / (k + 1))
        return shape * budget / (a @ shape), a, B
    shape = (B / a**2) ** (1 / (k + 2))
    return shape * budget / np.sqrt(np.sum((a * shape) ** 2)), a, B


@pytest.mark.parametrize("method", ["wc", "rss"])
@pytest.mark.parametrize("model, k", [("sutherland", 1.5), ("spotts", 2.0), ("reciprocal", 1.0)])
def test_lagrange_closed_form(with_tolerances, method, model, k):
    study = linear_study(with_tolerances, model, k)
    surrogate = Surrogate(Stackup.of(study, method, 3.0))  # normal +-3 sigma: coverage * c = 1
    assert surrogate.problem.is_dpp()
    T = dict(zip(surrogate.s.free, surrogate.solve((0.8, 0.8)), strict=True))
    want, a, B = closed_form(study, method, k, 0.8)
    got = np.array([T[s] for s in B_COST])
    np.testing.assert_allclose(got, want, rtol=1e-4)
    if method == "rss":  # k B_i T_i^-k / (a_i^2 T_i^2) is the same for every source
        invariant = k * B * got ** (-k) / (a**2 * got**2)
        np.testing.assert_allclose(invariant, invariant.mean(), rtol=1e-4)


def test_cost_falls_as_the_budget_grows(paper):
    df = sweep(paper, 0.4, 3.0, 8)
    costs = df.cost.to_numpy(dtype=float)
    assert (df.status == "optimal").all()
    assert np.all(np.diff(costs) < 0)


def test_sweep_reuse_gives_the_same_costs(paper):
    a, b = sweep(paper, 0.5, 2.0, 4, reuse=True), sweep(paper, 0.5, 2.0, 4, reuse=False)
    np.testing.assert_allclose(a.cost.to_numpy(float), b.cost.to_numpy(float), rtol=1e-6)


def test_locking_a_source_at_its_optimum_changes_nothing(with_tolerances):
    study = linear_study(with_tolerances, "sutherland", 1.5)
    s1 = Surrogate(Stackup.of(study, "rss", 3.0))
    T1 = dict(zip(s1.s.free, s1.solve((0.8, 0.8)), strict=True))
    locked = linear_study(
        with_tolerances, "sutherland", 1.5, {"eps15y": T1["eps15y"]}, "locked.toml"
    )
    s2 = Surrogate(Stackup.of(locked, "rss", 3.0))
    assert "eps15y" not in s2.s.free
    T2 = dict(zip(s2.s.free, s2.solve((0.8, 0.8)), strict=True))
    for name, t in T2.items():
        assert t == pytest.approx(T1[name], rel=1e-4), name


def test_verified_yield_holds_in_an_independent_run(with_tolerances):
    body = "".join(
        f"{s} = {{ band = 10 }}\n"
        for s in ("delta12x", "eps15y", "eps56y", "delta15y", "eps15x", "eps56x", "delta56x")
    )
    study = with_tolerances(body)
    result = allocate(study, 0.6, 0.6, 0.99, "rss", samples=8192, seed=1)
    assert result.status == "verified"
    assert result.yield_ci[0] >= 0.99
    independent = tolalloc.simulate(result.study, 65536, seed=12345)
    assert independent.yield_ >= 0.99
    assert result.study.budget.x_px == 0.6


def test_rounding_is_down_to_the_step_and_the_series(paper):
    T = np.array([2.97, 14.2, 0.99999999])
    names = ["delta12x", "eps15y", "delta12y"]
    np.testing.assert_allclose(round_down(T, names, paper.allocation), [2.0, 14.0, 1.0])
    from dataclasses import replace

    r10 = replace(paper.allocation, series="R10")
    np.testing.assert_allclose(
        round_down(np.array([2.97, 14.2, 0.07]), names, r10), [2.5, 12.5, 0.063]
    )


def test_allocate_json_and_revision(cli, paper, tmp_path):
    out = tmp_path / "revB.toml"
    result = cli(
        "allocate",
        paper.path,
        "--budget-x",
        "0.8",
        "--budget-y",
        "0.8",
        "--samples",
        "4096",
        "--out",
        out,
        "--json",
    )
    assert result.exit_code == 0, result.output
    d = json.loads(result.output)
    assert {
        "status",
        "method",
        "cost",
        "tolerances",
        "verified_yield",
        "yield_ci",
        "iterations",
    } <= set(d)
    assert d["status"] == "verified" and d["yield_ci"][0] >= 0.9973
    rev = tolalloc.load_study(out)
    assert rev.revision == "B" and rev.parent_path.resolve() == paper.path.resolve()
    assert rev.record["parent_sha256"] == paper.sha256 and rev.record["method"] == "rss"
    assert rev.record["verified_yield"] == d["verified_yield"] and rev.budget.x_px == 0.8
    for name, t in d["tolerances"].items():
        assert rev.tolerances[name].half_width == pytest.approx(t)
        step = 1.0
        assert t / step == pytest.approx(round(t / step)) or rev.tolerances[name].locked
    assert "# The paper takes the rail's running errors" in out.read_text()  # comments kept
    # Never overwritten.
    before = out.read_bytes()
    again = cli("allocate", paper.path, "--budget-x", "0.8", "--budget-y", "0.8", "--out", out)
    assert again.exit_code == 2 and "never overwritten" in again.output
    assert out.read_bytes() == before
    # The diff of the two revisions.
    diff = json.loads(cli("diff", paper.path, out, "--json").output)
    rows = {r["name"]: r for r in diff["sources"]}
    assert rows["eps56y"]["new_band"] == pytest.approx(d["tolerances"]["eps56y"])
    assert rows["eps56y"]["old_band"] == 30 and rows["eps56y"]["change"] == "tighter"
    assert rows["delta23sx"]["change"] == "same"
    assert diff["new_cost"] == pytest.approx(d["cost"])
    text = cli("diff", paper.path, out)
    assert text.exit_code == 0 and "tighter" in text.output


def test_infeasible_budget_names_what_binds(cli, paper, tmp_path):
    out = tmp_path / "never.toml"
    result = cli("allocate", paper.path, "--budget-x", "0.1", "--out", out)
    assert result.exit_code == 2
    assert "no allocation within the bounds" in result.output
    assert "x at (" in result.output and "delta23sx (locked" in result.output
    assert "Traceback" not in result.output and not out.exists()


def test_every_band_locked_is_refused(cli, with_tolerances, tmp_path):
    study = with_tolerances("delta12x = { band = 10, lock = true }\n")
    result = cli("allocate", study.path)
    assert result.exit_code == 2 and "locked" in result.output


def test_wc_allocation_and_sweep_on_the_command_line(cli, paper):
    r = cli(
        "allocate",
        paper.path,
        "--method",
        "wc",
        "--budget-x",
        "1.5",
        "--budget-y",
        "1.5",
        "--samples",
        "2048",
        "--json",
    )
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["method"] == "wc"
    s = cli("allocate", paper.path, "--sweep", "0.5:2:4", "--json")
    rows = json.loads(s.output)["sweep"]
    assert [row["budget_px"] for row in rows] == [0.5, 1.0, 1.5, 2.0]
    assert cli("allocate", paper.path, "--sweep", "0.5:2:4").exit_code == 0


@pytest.mark.parametrize(
    "args, message",
    [
        (["--method", "mc"], "--method"),
        (["--yield", "1.5"], "--yield"),
        (["--budget-x", "-1"], "--budget-x"),
        (["--sweep", "1:0.5:3"], "--sweep"),
        (["--sweep", "abc"], "LO:HI:N"),
    ],
)
def test_allocate_bad_options(cli, paper, args, message):
    r = cli("allocate", paper.path, *args)
    assert r.exit_code == 2 and message in r.output and "Traceback" not in r.output


def test_next_revision():
    assert [next_revision(r) for r in ("A", "Z", "AZ", "7", "B.2")] == [
        "B",
        "AA",
        "BA",
        "8",
        "B.2.1",
    ]


def test_result_table(paper):
    r = allocate(paper, 1.0, 1.0, 0.99, samples=2048)
    df = r.to_pandas()
    assert set(df.change) <= {"tighter", "looser", "same"}
    assert df[df.locked].change.eq("same").all()
    assert df.cost_proposed.sum() == pytest.approx(r.cost)


def test_going_round_the_loop_never_makes_the_drawing_dearer(paper, tmp_path):
    from tolalloc.study.revisions import write_revision

    first = allocate(paper, 1.0, 1.0, 0.9973, samples=4096, seed=5)
    rev = tolalloc.load_study(write_revision(first, tmp_path / "revB.toml"))
    again = allocate(rev, 1.0, 1.0, 0.9973, samples=4096, seed=5)
    assert again.status == "verified"
    assert again.cost <= again.cost_before + 1e-9
    assert again.cost_before == pytest.approx(first.cost)


def test_current_bands_that_verify_and_cost_less_are_kept(with_tolerances):
    """Bands at the unrounded optimum verify; rounding down could only make a proposal dearer."""
    study = linear_study(with_tolerances, "sutherland", 1.5)
    first = allocate(study, 0.8, 0.8, 0.99, "rss", samples=4096, seed=2)
    optimum = first.continuous
    body = "".join(
        f"{s} = {{ band = {optimum[s]!r}, min = 0.001, max = 10000, "
        f'cost = {{ model = "sutherland", B = {b}, k = 1.5 }} }}\n'
        for s, b in B_COST.items()
    )
    current = with_tolerances(body, "at_optimum.toml", replace=ONE_POINT)
    again = allocate(current, 0.8, 0.8, 0.99, "rss", samples=4096, seed=2)
    assert again.kept_current and again.status == "verified"
    assert again.tolerances == pytest.approx(optimum)
    assert again.cost == pytest.approx(again.cost_before)
    assert again.attempts[-1].current and again.attempts[-1].passed
