"""Allocation oracles: closed-form Lagrange allocations, monotone cost, locking at
the optimum, independent verification; revisions, diff and infeasible budgets."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import PAPER

import tolalloc
from tolalloc.analysis.allocation import Stackup, Surrogate, allocate, round_down, sweep
from tolalloc.study.revisions import next_revision

_FIELD = {"x_mm": "[30.0, 30.0]", "nx": "1", "y_mm": "[-40.0, -40.0]", "ny": "1"}
#: The paper study's field keys replaced by one point at (30, -40) mm.
ONE_POINT = [
    (re.search(rf"^{key} = .*$", PAPER.read_text(), re.M).group(0), f"{key} = {value}")
    for key, value in _FIELD.items()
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
    import time

    t0 = time.perf_counter()
    a = sweep(paper, 0.5, 2.0, 4, reuse=True)
    assert 0 < a.attrs["solve_s"] <= time.perf_counter() - t0 and a.attrs["method"] == "rss"
    b = sweep(paper, 0.5, 2.0, 4, reuse=False)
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
    names = ["linear", "angular", "linear"]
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
    # The machines and the interval of the final run, as its own record has them: the
    # sequential test may stop before --samples (the record once said 4096 regardless).
    last = d["attempts"][-1]
    assert d["verified_samples"] == last["samples"] and d["verdict_ci"] == last["yield_ci"]
    assert d["verified_yield"] * d["verified_samples"] == pytest.approx(
        round(d["verified_yield"] * d["verified_samples"]), abs=1e-6
    )  # k of the machines run
    rev = tolalloc.load_study(out)
    assert rev.record["verified_samples"] == d["verified_samples"] and rev.record["samples"] == 4096
    assert rev.record["verdict_ci"] == d["verdict_ci"] and rev.record["status"] == "verified"
    # The revision reproduces its verified yield on the seed its final run used (recorded
    # as text: derived seeds use 64 bits); the allocation's own seed (0) did not.
    from tolalloc.analysis.montecarlo import simulate

    seed = int(rev.record["verified_seed"])
    assert seed == d["verified_seed"] == last["seed"] and seed != 0
    again = simulate(rev, d["verified_samples"], seed)
    assert again.yield_ == d["verified_yield"] and list(again.yield_ci) == d["yield_ci"]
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


def test_sweep_refuses_what_it_would_ignore(cli, paper, tmp_path):
    """--sweep is the surrogate alone: a revision file, budgets or samples given with it
    were silently dropped (no file written, exit 0); now refused before any work."""
    out = tmp_path / "next.toml"
    for extra in (["--out", out], ["--budget-x", "1.5"], ["--yield", "0.99", "--samples", "64"]):
        r = cli("allocate", paper.path, "--sweep", "0.5:2:4", *extra)
        assert r.exit_code == 2, r.output
        assert "surrogate alone" in r.output and all(
            str(a) in r.output for a in extra if str(a).startswith("--")
        )
    assert not out.exists()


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
    import time

    t0 = time.perf_counter()
    r = allocate(paper, 1.1, 1.2, 0.99, samples=2048)
    assert 0 < r.solve_s < time.perf_counter() - t0
    # Passing means the lower end of the yield's 95 % interval clears the target.
    for a in r.attempts:
        assert a.passed == (a.yield_ci[0] >= 0.99) and a.yield_ci[0] < a.yield_ <= a.yield_ci[1]
    d = r.to_dict()
    assert d["budget_px"] == {"x": 1.1, "y": 1.2} and d["yield_target"] == 0.99
    s = r.surrogate_scale
    assert d["surrogate_budget_px"] == pytest.approx({"x": s * 1.1, "y": s * 1.2})
    assert d["iterations"] == len(r.attempts) == len(d["attempts"])
    assert [a["yield"] for a in d["attempts"]] == [a.yield_ for a in r.attempts]
    assert d["samples"] == 2048 and d["seed"] == 0 and d["kept_current"] is False
    assert d["cost_before"] == pytest.approx(18 + 7 + 1 / 3 + 44 / 3)  # 18 bands at 10 / 10,
    # gantry and bracket 1.5 + 3 + 1.5 + 3 x 400 / 900, locked rail 2 + 10 / 3 + 10 / 3 + 3 x 2
    assert d["units"]["delta12x"] == "um" and d["units"]["eps15y"] == "arcsec"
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


def test_current_bands_off_the_drawing_step_are_not_kept(with_tolerances):
    """Bands at the unrounded optimum verify and cost less than any rounding, but a
    drawing states bands on its step: the answer is the rounded proposal."""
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
    assert not again.kept_current and again.status == "verified"
    assert again.tolerances == again.rounded == first.rounded
    assert all(t == round(t) for t in again.tolerances.values())
    assert again.cost > again.cost_before  # dearer, and still the answer
    assert not any(a.current for a in again.attempts)  # off the step: not even tried


def test_current_bands_on_the_step_are_kept_unless_the_proposal_is_cheaper(with_tolerances):
    """Bands of 1 um on the step, within their bounds, verify at a loose budget but
    cost far more than the proposal: they are tried and replaced. The proposal
    allocated again is kept, its last attempt the current bands at the full budget."""
    body = "".join(
        f'{s} = {{ band = 1, max = 100, cost = {{ model = "sutherland", B = {b}, k = 1.5 }} }}\n'
        for s, b in B_COST.items()
    )
    tight = _one_point(with_tolerances, body)
    first = allocate(tight, 1.5, 1.5, 0.99, "rss", samples=2048, seed=2)
    assert not first.kept_current and first.cost < 0.5 * first.cost_before
    assert not any(a.current for a in first.attempts)  # the proposal is cheaper: no run
    from tolalloc.study.revisions import write_revision

    rev = tolalloc.load_study(write_revision(first, tight.path.parent / "revB.toml"))
    again = allocate(rev, 1.5, 1.5, 0.99, "rss", samples=2048, seed=2)
    assert again.kept_current and again.tolerances == first.tolerances
    assert again.cost == again.cost_before == first.cost
    assert again.attempts[-1].current and again.attempts[-1].passed
    assert again.attempts[-1].scale == 1.0 and again.attempts[-1].budget_px == (1.5, 1.5)
    assert sum(a.rounded for a in again.attempts) == 1  # the proposal itself is not run


def _one_point(with_tolerances, body, name="study.toml", extra=()):
    return with_tolerances(body, name, replace=ONE_POINT + list(extra))


def test_bounds_hold_and_current_bands_outside_them_are_not_kept(with_tolerances, tmp_path):
    """A band above its own max is never proposed back, however cheap and verified it is.

    Every other band is at its max, so the proposal (delta12x at 8) costs more than
    the current bands, which verify at this loose budget: they once stood."""
    from tolalloc.study.revisions import write_revision

    body = "delta12x = { band = 10, max = 8 }\neps15y = { band = 10, min = 4, max = 10 }\n"
    body += "delta56x = { band = 10, max = 10 }\n"
    with pytest.warns(UserWarning, match="max = 8"):
        study = _one_point(with_tolerances, body)
    result = allocate(study, 3.0, 3.0, 0.99, "rss", samples=2048, seed=1)
    assert not result.kept_current and result.status == "verified"
    assert result.tolerances == {"delta12x": 8.0, "eps15y": 10.0, "delta56x": 10.0}
    assert not any(a.current for a in result.attempts)  # outside its bounds: not even tried
    rev = tolalloc.load_study(write_revision(result, tmp_path / "revB.toml"))
    assert rev.tolerances["delta12x"].half_width == 8.0


STEP_001 = [
    ("step_linear = 1.0 ", "step_linear = 0.01 "),
    ("step_angular = 1.0 ", "step_angular = 0.01 "),
]


def test_rounding_carries_the_steps_decimals():
    from tolalloc.study.loader import AllocationSettings

    fine = AllocationSettings(step_linear=0.01, step_angular=0.25)
    got = round_down(np.array([12.034, 7.3, 0.0999]), ["linear", "angular", "linear"], fine)
    assert [repr(float(v)) for v in got] == ["12.03", "7.25", "0.09"]
    r20 = AllocationSettings(series="R20")
    got = round_down(np.array([0.1125, 1.13e-4, 2250.0]), ["linear"] * 3, r20)
    assert [repr(float(v)) for v in got] == ["0.112", "0.000112", "2240.0"]


def test_rounding_keeps_values_on_the_grid_and_a_hair_under_it():
    from tolalloc.study.loader import AllocationSettings

    r20 = AllocationSettings(series="R20")
    on = np.array([2.5, 100.0, 0.063, 9.0])
    np.testing.assert_array_equal(round_down(on, ["linear"] * 4, r20), [2.5, 100.0, 0.063, 9.0])
    hair = on * (1 - 1e-13)
    np.testing.assert_array_equal(round_down(hair, ["linear"] * 4, r20), [2.5, 100.0, 0.063, 9.0])
    step = AllocationSettings(step_linear=0.5)
    np.testing.assert_array_equal(
        round_down(np.array([3.0, 3.0 * (1 - 1e-9), 3.49]), ["linear"] * 3, step), [3.0, 3.0, 3.0]
    )
    lower = np.array([2.6, 0.5, 3.2])  # rounding down never leaves a bound
    np.testing.assert_array_equal(
        round_down(np.array([2.9, 2.9, 3.4]), ["linear"] * 3, step, lower), [2.6, 2.5, 3.2]
    )
    with pytest.raises(ValueError):
        round_down(np.array([1.0, 2.0]), ["linear"], step)


def test_bands_on_a_fine_step_are_written_with_its_decimals(with_tolerances, tmp_path):
    """JSON and revision file show 12.03, not 12.030000000000001."""
    import tomllib

    from tolalloc.study.revisions import write_revision
    from tolalloc.study.steps import decimals

    body = "".join(
        f'{s} = {{ band = {band}, cost = {{ model = "sutherland", B = {b}, k = 1.5 }} }}\n'
        for (s, b), band in zip(B_COST.items(), (10, "[-5, 8]", 10, 10, 10), strict=True)
    )
    study = _one_point(with_tolerances, body, extra=STEP_001)
    result = allocate(study, 0.8, 0.8, 0.99, "rss", samples=2048, seed=3)
    text = json.dumps(result.to_dict())
    for name, t in result.tolerances.items():
        assert decimals(t) <= 2 and f'"{name}": {t!r}' in text
    out = write_revision(result, tmp_path / "revB.toml")
    bands = tomllib.loads(out.read_text())["tolerances"]
    for name in B_COST:
        band = bands[name]["band"]
        for v in band if isinstance(band, list) else [band]:
            assert decimals(v) <= 2, (name, band)
    lo, hi = bands["delta56x"]["band"]  # asymmetric: its centre 1.5 is kept
    assert (lo + hi) / 2 == pytest.approx(1.5) and hi - lo == pytest.approx(
        2 * result.tolerances["delta56x"]
    )


def _cost_by_hand(study_text_path, bands):
    """Cost from the study file's own numbers: w (A + B T^-k), reciprocal k = 1."""
    import tomllib

    doc = tomllib.loads(Path(study_text_path).read_text())
    total = 0.0
    for name, t in bands.items():
        kind = "linear" if name.startswith("delta") else "angular"
        model = dict(doc["costs"][kind])
        entry = doc["tolerances"][name]
        if isinstance(entry, dict) and "cost" in entry:
            model |= entry["cost"]
        k = {"reciprocal": 1.0, "spotts": 2.0}.get(model["model"], model.get("k", 1.0))
        total += model.get("weight", 1.0) * (model.get("A", 0.0) + model["B"] * t**-k)
    return total


PAPER_LOCKED = {
    "delta23sx": 5.0,
    "delta23sy": 3.0,
    "delta23sz": 3.0,
    "eps23sx": 5.0,
    "eps23sy": 5.0,
    "eps23sz": 5.0,
}


def test_the_cost_curve_counts_the_locked_bands(paper):
    """Paper study at 2 px: the curve is 19.53 for the free bands plus 14.67 locked (the
    issue's 19.84 was with the old 5x-current caps; the general tolerances are looser)."""
    df = sweep(paper, 2.0, 3.0, 2)
    locked = _cost_by_hand(paper.path, PAPER_LOCKED)
    assert locked == pytest.approx(14.6667, abs=1e-4)
    stack = Stackup.of(paper, "rss", 3.0)
    free = dict(zip(stack.free, Surrogate(stack).solve((2.0, 2.0)), strict=True))
    assert _cost_by_hand(paper.path, free) == pytest.approx(19.53, abs=0.01)
    assert df.cost[0] == pytest.approx(_cost_by_hand(paper.path, free) + locked, rel=1e-9)


def test_the_cost_curve_at_the_proposals_budget_is_its_cost(with_tolerances):
    """One definition of cost: with a step too fine to matter and a budget that verifies
    at once, the proposal is the curve's point at its budget."""
    study = linear_study(with_tolerances, "sutherland", 1.5, {"eps15y": 4.0})
    fine = [
        ("step_linear = 1.0 ", "step_linear = 1e-6 "),
        ("step_angular = 1.0 ", "step_angular = 1e-6 "),
    ]
    text = study.path.read_text()
    for old, new in fine:
        text = text.replace(old, new)
    study.path.write_text(text)
    study = tolalloc.load_study(study.path)
    result = allocate(study, 0.8, 0.8, 0.99, "rss", samples=2048, seed=2)
    assert result.surrogate_scale == 1.0 and not result.kept_current
    curve = sweep(study, 0.8, 1.6, 2).cost[0]
    assert curve == pytest.approx(result.cost, rel=1e-5)
    assert curve == pytest.approx(_cost_by_hand(study.path, result.tolerances), rel=1e-5)
    assert result.cost_continuous == pytest.approx(curve, rel=1e-9)


class _Threshold:
    """A stand-in verification: passes at scales up to ``passes``, fails above, and the
    surrogate is infeasible below ``infeasible``."""

    def __init__(self, passes, infeasible=0.0):
        self.passes, self.infeasible, self.tried = passes, infeasible, []

    def __call__(self, scale):
        from tolalloc.analysis.verification import Trial
        from tolalloc.errors import InfeasibleBudget

        self.tried.append(scale)
        if scale < self.infeasible:
            raise InfeasibleBudget(f"infeasible at {scale}")
        return Trial(np.array([scale]), None, None, scale <= self.passes)


@pytest.mark.parametrize("passes", [0.37, 0.9, 0.013])
def test_bisection_finds_the_largest_passing_scale_to_two_percent(passes):
    from tolalloc.analysis.allocation import BISECTION, _bisect

    fake = _Threshold(passes)
    scale, trial = _bisect(fake, (1.0, 1.0), 0.99)
    assert trial.passed and trial.bands[0] == scale
    assert passes * (1 - BISECTION["rtol"]) <= scale <= passes
    assert fake.tried[0] == 1.0 and len(fake.tried) <= 16
    # Halving until a pass, then bisecting between the last pass and the last failure.
    first_pass = next(i for i, s in enumerate(fake.tried) if s <= passes)
    assert fake.tried[: first_pass + 1] == [0.5**i for i in range(first_pass + 1)]


def test_bisection_stops_as_soon_as_the_bracket_is_within_two_percent():
    """By hand: halve until a pass (0.25), then bisect [pass, fail] until
    (fail - pass) / fail < 2 %: [0.3672, 0.3711] is 1.05 % wide."""
    from tolalloc.analysis.allocation import _bisect

    fake = _Threshold(0.37)
    scale, _ = _bisect(fake, (1.0, 1.0), 0.99)
    assert fake.tried == [1.0, 0.5, 0.25, 0.375, 0.3125, 0.34375, 0.359375, 0.3671875, 0.37109375]
    assert scale == 0.3671875


class _Undecided(_Threshold):
    """Passes up to ``passes``, stops undecided up to ``undecided``, fails above."""

    def __init__(self, passes, undecided):
        super().__init__(passes)
        self.undecided = undecided

    def __call__(self, scale):
        from dataclasses import replace

        trial = super().__call__(scale)
        if self.passes < scale <= self.undecided:
            trial = replace(trial, decision="undecided")
        return trial


def test_an_undecided_trial_close_above_a_pass_ends_the_bisection():
    """By hand: passes up to 0.36, undecided up to 0.40. Halve to a pass (0.25), then
    0.375 is undecided 33 % above it (go on), 0.3125, 0.34375 and 0.359375 pass, and
    0.3671875 is undecided 2.1 % above 0.359375, within 4 %: the search ends there,
    where the 2 % bracket alone would have tried 0.36328125 too (undecided again)."""
    from tolalloc.analysis.allocation import _bisect

    fake = _Undecided(passes=0.36, undecided=0.40)
    scale, trial = _bisect(fake, (1.0, 1.0), 0.99)
    assert fake.tried == [1.0, 0.5, 0.25, 0.375, 0.3125, 0.34375, 0.359375, 0.3671875]
    assert scale == 0.359375 and trial.passed


def test_an_undecided_trial_far_above_a_pass_or_before_any_is_a_failure():
    """By hand: 1.0 and 0.5 undecided (no pass yet: halve), 0.25 passes, 0.375 and 0.3125
    undecided but 33 % and 20 % above it (bisect on), 0.28125 and 0.296875 pass, and
    0.3046875 is undecided 2.6 % above 0.296875: the end."""
    from tolalloc.analysis.allocation import _bisect

    fake = _Undecided(passes=0.3, undecided=1.0)
    scale, _ = _bisect(fake, (1.0, 1.0), 0.99)
    assert fake.tried == [1.0, 0.5, 0.25, 0.375, 0.3125, 0.28125, 0.296875, 0.3046875]
    assert scale == 0.296875


def test_bisection_stops_at_once_when_the_full_budget_passes():
    from tolalloc.analysis.allocation import _bisect

    fake = _Threshold(1.0)
    assert _bisect(fake, (1.0, 1.0), 0.99)[0] == 1.0 and fake.tried == [1.0]


def test_bisection_bisects_above_an_infeasible_floor():
    """Infeasible below 0.26, failing above: the bracket closes between the two."""
    from tolalloc.analysis.allocation import _bisect
    from tolalloc.errors import InfeasibleBudget

    fake = _Threshold(passes=0.0, infeasible=0.26)
    with pytest.raises(InfeasibleBudget) as err:
        _bisect(fake, (0.7, 0.8), 0.995)
    message = str(err.value)
    assert message.startswith("no allocation within the bounds meets (0.7, 0.8) px at 99.50 %")
    assert "infeasible at 0.25" in message  # the last infeasible trial's own explanation
    assert fake.tried == [1.0, 0.5, 0.25, 0.375, 0.3125, 0.28125, 0.265625, 0.2578125, 0.26171875]
    # It stops once failure and infeasibility are 2 % apart (0.2617 against 0.2578).
    assert "stays below target down to 0.261719 of the first-order budget" in message
    assert "and 0.257812 of it is infeasible." in message


def test_bisection_infeasible_at_the_full_budget_says_why():
    from tolalloc.analysis.allocation import _bisect
    from tolalloc.errors import InfeasibleBudget

    fake = _Threshold(passes=1.0, infeasible=2.0)
    with pytest.raises(InfeasibleBudget, match="infeasible at"):
        _bisect(fake, (1.0, 1.0), 0.99)
    assert fake.tried == [1.0]  # every smaller budget is infeasible too: no more solves
