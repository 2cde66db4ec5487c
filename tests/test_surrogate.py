"""The allocation's surrogate against independent oracles: closed forms with a
locked source, the first-order stacks at every row, an independent scipy solve,
and the argument checks of the allocation API."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
from conftest import PAPER
from scipy.optimize import minimize
from test_allocation import B_COST, ONE_POINT, linear_study

import tolalloc
from tolalloc.analysis.allocation import Stackup, Surrogate, allocate, sweep
from tolalloc.analysis.stacks import stacks
from tolalloc.errors import ParameterError

LOCKED = ("eps15y", 4.0)  # a locked source and its half-width


def _row_x(study):
    """|px per drawing unit| of the one point's x row, per source of B_COST."""
    J = tolalloc.jacobian_px(study)[0, 0]
    return {s: abs(J[study.sources.index(s)]) for s in B_COST}


@pytest.mark.parametrize("method", ["wc", "rss"])
def test_a_locked_source_uses_up_its_share_of_the_budget(with_tolerances, method):
    """Lagrange with one source locked at t_L: the free sources share what it leaves.

    WC: sum_free a_i T_i = B - a_L t_L; RSS: sum_free (a_i T_i)^2 = B^2 - (a_L t_L)^2
    (normal bands at +-3 sigma, coverage 3, so coverage * sigma = t).
    """
    k, budget = 1.5, 0.8
    name, t_locked = LOCKED
    study = linear_study(with_tolerances, "sutherland", k, {name: t_locked})
    surrogate = Surrogate(Stackup.of(study, method, 3.0))
    T = dict(zip(surrogate.s.free, surrogate.solve((budget, budget)), strict=True))
    a = _row_x(study)
    free = [s for s in B_COST if s != name]
    af, B = np.array([a[s] for s in free]), np.array([B_COST[s] for s in free])
    if method == "wc":
        left = budget - a[name] * t_locked
        shape = (B / af) ** (1 / (k + 1))
        want = shape * left / (af @ shape)
    else:
        left = np.sqrt(budget**2 - (a[name] * t_locked) ** 2)
        shape = (B / af**2) ** (1 / (k + 2))
        want = shape * left / np.sqrt(np.sum((af * shape) ** 2))
    assert left < 0.95 * budget  # the locked source's share is not negligible
    np.testing.assert_allclose([T[s] for s in free], want, rtol=1e-4)


def test_wc_stack_is_the_first_order_worst_case_at_every_row(paper):
    """Free and locked sources together: the surrogate's WC stack at the current bands
    is stacks()' worst case at all 242 rows, and with the free bands at zero what is
    left is the locked sources' sum |a| t (plus the mean term) at every row."""
    s = Stackup.of(paper, "wc", 3.0)
    assert s.locked and s.free
    np.testing.assert_allclose(s.stack(s.current), stacks(paper)["wc_px"].reshape(-1), rtol=1e-12)
    only_locked = paper.with_bands({n: 0.0 for n in s.free})
    want = stacks(only_locked)["wc_px"].reshape(-1)
    assert want.min() > 0.05  # the locked rail errors use up a visible share everywhere
    np.testing.assert_allclose(s.stack(np.zeros(len(s.free))), want, rtol=1e-12)


def test_rss_stack_is_the_first_order_rss_for_normal_bands(with_tolerances):
    body = "".join(f"{s} = {{ band = {b} }}\n" for s, b in (("delta12x", 10), ("eps15y", 20)))
    body += "eps56y = { band = 30, lock = true }\ndelta56x = { band = [-5, 8] }\n"
    study = with_tolerances(body)
    s = Stackup.of(study, "rss", 3.0)
    assert s.locked == ["eps56y"]
    np.testing.assert_allclose(s.stack(s.current), stacks(study)["rss_px"].reshape(-1), rtol=1e-12)


#: The paper study's cost models as its file states them: (B, exponent) of B / T^k.
PAPER_COST = {"eps15": (400.0, 2.0), "eps56": (400.0, 2.0)}
#: Standard deviation over half-width of the paper's locked rail errors (one rail
#: position): periodic A sin(.), A ~ U(0, t): sqrt(1/3 * 1/2); polynomial within
#: A t, A ~ U(0, 1): sqrt(1/3); a normal band at +-3 sigma: 1/3.
PAPER_LOCKED_RATIO = {
    "delta23sx": 1 / np.sqrt(6.0),
    "delta23sy": 1 / np.sqrt(3.0),
    "delta23sz": 1 / np.sqrt(3.0),
    "eps23sx": 1 / 3.0,
    "eps23sy": 1 / np.sqrt(3.0),
    "eps23sz": 1 / np.sqrt(3.0),
}


def _independent_optimum(study, method, budget):
    """The cheapest free bands by scipy's SLSQP in log half-widths, from the Jacobian alone."""
    J = tolalloc.jacobian_px(study).reshape(-1, len(study.sources))  # (R, S)
    tols = study.tolerances
    locked = list(PAPER_LOCKED_RATIO)
    free = [n for n in study.sources if n in tols and n not in locked]
    col = [study.sources.index(n) for n in free]
    lcol = [study.sources.index(n) for n in locked]
    t_locked = np.array([tols[n].half_width for n in locked])
    sig_locked = t_locked * np.array(list(PAPER_LOCKED_RATIO.values()))
    B, k = np.array([PAPER_COST.get(n[:5], (10.0, 1.0)) for n in free]).T
    if method == "wc":
        fixed = np.abs(J[:, lcol]) @ t_locked

        def stack(T):
            return np.abs(J[:, col]) @ T + fixed
    else:
        fixed = np.sum((3.0 * J[:, lcol] * sig_locked) ** 2, axis=1)

        def stack(T):  # free bands are normal at +-3 sigma: 3 sigma = T
            return np.sqrt(np.sum((J[:, col] * T) ** 2, axis=1) + fixed)

    current = np.array([tols[n].half_width for n in free])
    # 1 um / arcsec up to the study's general tolerances, +-100 um and +-300 arcsec
    bounds = [(0.0, np.log(100.0 if n.startswith("delta") else 300.0)) for n in free]
    res = minimize(
        lambda u: np.sum(B * np.exp(-k * u)),
        np.log(current) - 1.0,
        method="SLSQP",
        bounds=bounds,
        constraints=[{"type": "ineq", "fun": lambda u: budget - stack(np.exp(u))}],
        options={"ftol": 1e-12, "maxiter": 500},
    )
    if method == "wc" and not res.success:
        # In log half-widths the linear WC constraint can stall SLSQP's line search; in
        # half-widths it is linear and the cost convex, so solve there instead.
        res = minimize(
            lambda T: np.sum(B * T**-k),
            current,
            method="SLSQP",
            bounds=[(1.0, np.exp(hi)) for _, hi in bounds],
            constraints=[{"type": "ineq", "fun": lambda T: budget - stack(T)}],
            options={"ftol": 1e-12, "maxiter": 500},
        )
        res.x = np.log(res.x)
    assert res.success, res.message
    return dict(zip(free, np.exp(res.x), strict=True)), res.fun


@pytest.mark.parametrize("method", ["rss", "wc"])
def test_paper_allocation_agrees_with_an_independent_solve(paper, method):
    budget = 1.5 if method == "rss" else 2.0
    want, free_cost = _independent_optimum(paper, method, budget)
    surrogate = Surrogate(Stackup.of(paper, method, 3.0))
    T = surrogate.solve((budget, budget))
    got = dict(zip(surrogate.s.free, T, strict=True))
    got_cost = sum(paper.cost_of(n).value(t) for n, t in got.items())
    assert got_cost == pytest.approx(free_cost, rel=1e-5)
    assert surrogate.s.slack(T, (budget, budget)).max() <= 1e-6


@pytest.mark.parametrize(
    "kwargs, parameter",
    [
        ({"budget_x": 0}, "budget_x"),
        ({"budget_y": 0.0}, "budget_y"),
        ({"budget_x": -1.0}, "budget_x"),
        ({"budget_y": float("nan")}, "budget_y"),
        ({"yield_target": 1.0}, "yield_target"),
        ({"yield_target": 0}, "yield_target"),
        ({"method": "RSS"}, "method"),
        ({"method": ""}, "method"),
        ({"samples": 0}, "samples"),
        ({"samples": 2.5}, "samples"),
        ({"samples": True}, "samples"),
        ({"seed": -1}, "seed"),
        ({"progress": True}, "progress"),
    ],
)
def test_allocate_checks_its_arguments(paper, kwargs, parameter):
    """A given value is checked, never replaced by the default (0 is not None)."""
    with pytest.raises(ParameterError) as err:
        allocate(paper, **kwargs)
    assert err.value.parameter == parameter
    assert str(err.value).startswith(f"{parameter}: expected")


def test_a_path_is_not_a_study(paper):
    for call in (lambda: allocate(str(paper.path)), lambda: sweep(str(paper.path), 0.5, 1.0, 2)):
        with pytest.raises(ParameterError, match="tolalloc.load_study") as err:
            call()
        assert err.value.parameter == "study"


@pytest.mark.parametrize(
    "args, parameter",
    [(("RSS", 3.0), "method"), (("wc ", 3.0), "method"), (("rss", 0.0), "coverage")],
)
def test_stackup_checks_its_arguments(paper, args, parameter):
    with pytest.raises(ParameterError) as err:
        Stackup.of(paper, *args)
    assert err.value.parameter == parameter


@pytest.mark.parametrize(
    "args, kwargs, parameter",
    [
        ((0.0, 1.0, 3), {}, "low"),
        ((1.0, 0.5, 3), {}, "high"),
        ((1.0, 1.0, 3), {}, "high"),
        ((0.5, 1.0, 1), {}, "n"),
        ((0.5, 1.0, 2.0), {}, "n"),
        ((0.5, 1.0, 3), {"method": "WC"}, "method"),
    ],
)
def test_sweep_checks_its_arguments(paper, args, kwargs, parameter):
    with pytest.raises(ParameterError) as err:
        sweep(paper, *args, **kwargs)
    assert err.value.parameter == parameter


def test_mean_terms_use_actual_means_for_rss_and_band_centres_for_wc(with_tolerances):
    """A shifted truncated normal: its mean is scipy's (pulled back by the cut), its
    worst-case range is centred on the band; a fixed value counts as it is."""
    from scipy import stats

    body = 'delta12x = { band = [-2, 10], distribution = "truncnormal", shift = 3.0 }\n'
    body += "eps15y = { value = 4.0 }\ndelta56x = 10\n"
    study = with_tolerances(body, replace=ONE_POINT)
    J = tolalloc.jacobian_px(study).reshape(2, -1)  # one point: (2, S)
    i, j = study.sources.index("delta12x"), study.sources.index("eps15y")
    sigma = 6.0 / 3.0
    mean = stats.truncnorm((-2 - 7) / sigma, (10 - 7) / sigma, loc=7.0, scale=sigma).mean()
    assert 4.0 < mean < 6.9  # the cut pulls the mean of the process (7) towards the centre (4)
    rss, wc = Stackup.of(study, "rss", 3.0), Stackup.of(study, "wc", 3.0)
    np.testing.assert_allclose(rss.mean, np.abs(J[:, i] * mean + J[:, j] * 4.0), rtol=1e-9)
    np.testing.assert_allclose(wc.mean, np.abs(J[:, i] * 4.0 + J[:, j] * 4.0), rtol=1e-12)


def test_bounds_keep_a_shifted_mean_inside_its_band(with_tolerances):
    body = "delta12x = { band = 10, shift = -4.0 }\neps15y = { band = 10, min = 2, max = 30 }\n"
    body += "delta56x = 10\n"
    s = Stackup.of(with_tolerances(body, replace=ONE_POINT), "rss", 3.0)
    lower, upper = dict(zip(s.free, s.lower, strict=True)), dict(zip(s.free, s.upper, strict=True))
    assert 4.0 < lower["delta12x"] < 4.0 + 1e-6 and upper["delta12x"] == 100.0  # general
    assert (lower["eps15y"], upper["eps15y"]) == (2.0, 30.0)
    assert (lower["delta56x"], upper["delta56x"]) == (1.0, 100.0)  # one step; general_linear
    assert s.within_bounds(s.current)
    assert s.within_bounds(s.lower) and s.within_bounds(s.upper)
    assert not s.within_bounds(s.upper * (1 + 1e-9)) and not s.within_bounds(s.lower * (1 - 1e-9))
    T = s.current.copy()
    T[s.free.index("eps15y")] = 31.0
    assert not s.within_bounds(T)
    T[s.free.index("eps15y")] = 1.9
    assert not s.within_bounds(T)


def test_an_empty_bound_is_a_study_error(with_tolerances):
    from tolalloc.errors import StudyError

    with pytest.warns(UserWarning, match="above its own max"):
        study = with_tolerances(
            "delta12x = { band = 10, shift = 4.0, max = 3 }\n", replace=ONE_POINT
        )
    with pytest.raises(StudyError, match="delta12x") as err:
        Stackup.of(study, "rss", 3.0)
    assert "max (3) must exceed min (4" in str(err.value)


def test_an_infeasible_budget_names_the_mean_shift(with_tolerances):
    from tolalloc.analysis.surrogate import explain_infeasible

    body = "eps15y = { value = 10.0 }\ndelta12x = { band = 10, min = 5 }\n"
    body += "delta56x = { band = 10, lock = true }\n"
    s = Stackup.of(with_tolerances(body, replace=ONE_POINT), "wc", 3.0)
    text = explain_infeasible(s, np.array([0.05, 0.07]))
    assert text.startswith(
        "no allocation within the bounds meets the budget (0.05 px in x, 0.07 px in y); binding:"
    )
    assert text.count("\n  ") == 1  # the one row over its budget (y: nothing moves in y here)
    assert "mean shifts and fixed values" in text
    assert "delta12x (at its min, 5 um)" in text and "delta56x (locked, 10 um)" in text
    a = _row_x(s.study)
    parts = (10 * a["delta56x"], 5 * a["delta12x"], 10 * a["eps15y"])  # WC: |a| t, |a| v
    assert (
        f"\n  x at (30, -40) mm needs {sum(parts):.3g} px; delta56x (locked, 10 um) "
        f"{parts[0]:.3g} px, delta12x (at its min, 5 um) {parts[1]:.3g} px, "
        f"mean shifts and fixed values {parts[2]:.3g} px"  # under 1 px, still named
    ) in text
    assert parts[2] < 1.0
    paper = Stackup.of(tolalloc.load_study(PAPER), "rss", 3.0)
    paper_text = explain_infeasible(paper, np.array([0.1, 0.1]))
    assert paper_text.count("\n  ") == 3  # the worst 3 rows
    for line in paper_text.splitlines()[1:]:  # each names what it needs and its 4 largest users
        assert line.count(" px") == 5, line
    assert "mean shifts" not in paper_text  # no shift, no fixed value: no such line


@pytest.mark.parametrize("method", ["wc", "rss"])
def test_a_fixed_value_uses_up_its_share_of_the_budget(with_tolerances, method):
    """A measured value v of a source adds |a v| to the stack: the free bands share
    budget - |a v| (WC: sum a T; RSS: sqrt(sum (a T)^2))."""
    k, budget, value = 1.5, 0.8, 2.0
    body = "".join(
        f"{s} = {{ band = 10, min = 0.001, max = 10000, "
        f'cost = {{ model = "sutherland", B = {b}, k = {k} }} }}\n'
        for s, b in B_COST.items()
        if s != "eps15y"
    )
    study = with_tolerances(body + f"eps15y = {{ value = {value} }}\n", replace=ONE_POINT)
    surrogate = Surrogate(Stackup.of(study, method, 3.0))
    T = dict(zip(surrogate.s.free, surrogate.solve((budget, budget)), strict=True))
    a = _row_x(study)
    free = [s for s in B_COST if s != "eps15y"]
    af, B = np.array([a[s] for s in free]), np.array([B_COST[s] for s in free])
    left = budget - a["eps15y"] * value
    assert left < 0.95 * budget
    if method == "wc":
        shape = (B / af) ** (1 / (k + 1))
        want = shape * left / (af @ shape)
    else:
        shape = (B / af**2) ** (1 / (k + 2))
        want = shape * left / np.sqrt(np.sum((af * shape) ** 2))
    np.testing.assert_allclose([T[s] for s in free], want, rtol=1e-4)


def test_a_constant_rail_table_is_its_value(paper_text, tmp_path):
    """Measured 7 arcsec of pitch along the whole rail acts on the stack as value = 7."""
    text = paper_text.split("[tolerances]")[0] + "[tolerances]\ndelta12x = 10\neps15x = 20\n"
    text += "delta12y = { value = 3.0 }\n"  # a mean of its own, which the table adds to
    (tmp_path / "pitch.csv").write_text("position_mm,value\n-150,7.0\n150,7.0\n")
    (tmp_path / "table.toml").write_text(
        text + 'eps23sy = { profile = "table", table = "pitch.csv" }\n'
    )
    (tmp_path / "value.toml").write_text(text + "eps23sy = { value = 7.0 }\n")
    table = tolalloc.load_study(tmp_path / "table.toml")
    value = tolalloc.load_study(tmp_path / "value.toml")
    for method in ("rss", "wc"):
        a, b = Stackup.of(table, method, 3.0), Stackup.of(value, method, 3.0)
        assert a.mean.max() > 0.02
        np.testing.assert_allclose(a.mean, b.mean, rtol=1e-12)
        np.testing.assert_allclose(a.stack(a.current), b.stack(b.current), rtol=1e-12)


@pytest.mark.parametrize("method", ["wc", "rss"])
@pytest.mark.parametrize("bound, factor", [("min", 1.1), ("max", 0.5)])
def test_a_binding_bound_acts_as_a_lock_at_the_bound(with_tolerances, method, bound, factor):
    """KKT: a source held at its min or max leaves the others the optimum they have
    when it is locked at that value."""
    free = linear_study(with_tolerances, "sutherland", 1.5, name="free.toml")
    s = Surrogate(Stackup.of(free, method, 3.0))
    T1 = dict(zip(s.s.free, s.solve((0.8, 0.8)), strict=True))
    at = float(factor * T1["eps15y"])
    text = free.path.read_text()
    band = 'eps15y = { band = 10, min = 0.001, max = 10000, cost = { model = "sutherland"'
    lo, hi = (at, 10000) if bound == "min" else (0.001, at)
    assert band in text
    text = text.replace(
        band, band.replace("min = 0.001, max = 10000", f"min = {lo!r}, max = {hi!r}")
    )
    (free.path.parent / "bound.toml").write_text(text)
    bounded = tolalloc.load_study(free.path.parent / "bound.toml")
    s2 = Surrogate(Stackup.of(bounded, method, 3.0))
    T2 = dict(zip(s2.s.free, s2.solve((0.8, 0.8)), strict=True))
    locked = linear_study(with_tolerances, "sutherland", 1.5, {"eps15y": at}, "locked.toml")
    s3 = Surrogate(Stackup.of(locked, method, 3.0))
    T3 = dict(zip(s3.s.free, s3.solve((0.8, 0.8)), strict=True))
    assert T2["eps15y"] == pytest.approx(at, rel=1e-6)
    for name, t in T3.items():
        assert T2[name] == pytest.approx(t, rel=1e-4), name


def test_a_solver_failure_is_a_numerical_error(with_tolerances, monkeypatch):
    from tolalloc.errors import NumericalError

    surrogate = Surrogate(Stackup.of(linear_study(with_tolerances, "spotts", 2.0), "rss", 3.0))

    def fail(**options):
        raise cp.SolverError("Clarabel gave up")

    monkeypatch.setattr(surrogate.problem, "solve", fail)
    with pytest.raises(NumericalError, match="'solver error'") as err:
        surrogate.solve((0.8, 0.8))
    assert isinstance(err.value.__cause__, cp.SolverError)


@pytest.fixture
def calibrated_constants(write_study):
    """The calibrated paper study with its rail errors as locked constants (normal, +-3
    sigma): every column is one source, so the surrogate's stacks are the calibrated
    first-order stacks of :func:`~tolalloc.analysis.stacks.calibrated_stacks`."""
    import re as _re

    text = PAPER.with_name("line_scan_paper_calibrated.toml").read_text()
    text = _re.sub(
        r"^(delta23s\w|eps23s\w) = .*$", r"\1 = { band = 4, lock = true }", text, flags=_re.M
    )
    return tolalloc.load_study(write_study(text, "cal_constants.toml"))


def test_the_calibrated_stacks_are_the_calibrated_first_order(calibrated_constants):
    """WC: sum |R| t plus the target noise at 3 sigma; RSS: 3 sigma = t for normal bands.
    The locked sources' terms are what they add to the stack with the free bands at 0."""
    from tolalloc.analysis.stacks import calibrated_stacks

    study = calibrated_constants
    zero = {n: 1e-12 for n in study.sources if n in study.tolerances}
    ref = calibrated_stacks(study, 3.0)
    noise = calibrated_stacks(study.with_bands(zero), 3.0)
    for method in ("wc", "rss"):
        s = Stackup.of(study, method, 3.0)
        assert len(s.locked) == 6 and s.locked_px.shape == (2 * len(study.field_mm), 6)
        want = ref[f"{method}_px"].reshape(-1)
        np.testing.assert_allclose(s.stack(s.current), want, rtol=1e-9)
        free_zero = {n: 1e-12 for n in s.free}
        locked_only = calibrated_stacks(study.with_bands(free_zero), 3.0)[f"{method}_px"]
        np.testing.assert_allclose(
            s.stack(np.zeros(len(s.free))), locked_only.reshape(-1), rtol=1e-9
        )
        floor = noise[f"{method}_px"].reshape(-1)
        if method == "wc":
            np.testing.assert_allclose(
                s.locked_px.sum(axis=1), locked_only.reshape(-1) - floor, atol=1e-9
            )
        else:
            np.testing.assert_allclose(
                np.sum(s.locked_px**2, axis=1), locked_only.reshape(-1) ** 2 - floor**2, atol=1e-9
            )
        # One locked source at a time: its own term, the others held at ~0.
        one = calibrated_stacks(study.with_bands(free_zero | {n: 1e-12 for n in s.locked[1:]}), 3.0)
        alone = one[f"{method}_px"].reshape(-1)
        got = alone - floor if method == "wc" else np.sqrt(np.maximum(alone**2 - floor**2, 0))
        np.testing.assert_allclose(s.locked_px[:, 0], got, atol=1e-7)


def test_a_free_rail_profile_is_refused_after_calibration(write_study):
    text = PAPER.with_name("line_scan_paper_calibrated.toml").read_text()
    text = text.replace(
        'delta23sy = { band = 3, profile = "polynomial", degree = 3, lock = true }',
        'delta23sy = { band = 3, profile = "polynomial", degree = 3 }',
    )
    study = tolalloc.load_study(write_study(text, "free_profile.toml"))
    with pytest.raises(tolalloc.StudyError) as err:
        Stackup.of(study, "rss", 3.0)
    assert str(err.value).endswith(
        "free_profile.toml: [tolerances] delta23sy: "
        "a rail profile must be locked to allocate after calibration"
    )


def test_a_locked_uniform_term_after_calibration_is_its_sigma(write_study):
    """RSS counts a locked band at coverage x sigma, WC at its half-width: for a uniform
    band sigma = t / sqrt(3), so the RSS term is 3 / sqrt(3) = sqrt(3) times the WC term."""
    import re as _re

    text = PAPER.with_name("line_scan_paper_calibrated.toml").read_text()
    text = _re.sub(
        r"^(delta23s\w|eps23s\w) = .*$", r"\1 = { band = 4, lock = true }", text, flags=_re.M
    )
    text = text.replace(
        "eps23sx = { band = 4, lock = true }",
        'eps23sx = { band = 4, lock = true, distribution = "uniform" }',
    )
    study = tolalloc.load_study(write_study(text, "cal_uniform.toml"))
    rss, wc = Stackup.of(study, "rss", 3.0), Stackup.of(study, "wc", 3.0)
    k = rss.locked.index("eps23sx")
    assert wc.locked_px[:, k].max() > 0
    np.testing.assert_allclose(rss.locked_px[:, k], np.sqrt(3.0) * wc.locked_px[:, k], rtol=1e-9)
    normal = rss.locked.index("delta23sx")  # normal, +-3 sigma: the same term either way
    np.testing.assert_allclose(rss.locked_px[:, normal], wc.locked_px[:, normal], rtol=1e-9)
