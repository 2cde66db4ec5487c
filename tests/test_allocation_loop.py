"""Going round the drawing loop: allocating an allocation's result again at the same
budget and yield changes nothing, the general tolerances cap every band whatever the
revision, and a source the stack does not see is set to its cap and said so once."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from test_allocation import ONE_POINT

import tolalloc
from tolalloc.analysis.allocation import allocate
from tolalloc.analysis.surrogate import Stackup
from tolalloc.study.revisions import write_revision

#: Five sources at one point; eps23y moves no image point anywhere (its Jacobian is zero).
SYNTHETIC = "".join(
    f"{s} = {{ band = 10 }}\n" for s in ("delta12x", "eps15y", "eps56y", "delta56x", "eps23y")
)


def _no_factor(text):
    """The study without caps of its own: no legacy ``loosest_factor`` (a cap relative to the
    current band) and the default general tolerances."""
    return re.sub(r"^(loosest_factor|general_linear|general_angular) = .*\n", "", text, flags=re.M)


@pytest.fixture
def synthetic(paper_text, write_study):
    text = _no_factor(paper_text).split("[tolerances]")[0]
    for old, new in ONE_POINT:
        text = text.replace(old, new)
    return tolalloc.load_study(write_study(text + "[tolerances]\n" + SYNTHETIC, "loop.toml"))


def _bands(study):
    return {n: t.half_width for n, t in study.tolerances.items() if t.random}


def _round(study, tmp_path, name, **kwargs):
    result = allocate(study, **kwargs)
    return result, tolalloc.load_study(write_revision(result, tmp_path / name))


def test_the_synthetic_loop_settles_and_the_insensitive_band_stays_at_its_cap(synthetic, tmp_path):
    args = {"budget_x": 0.8, "budget_y": 0.8, "yield_target": 0.99, "samples": 2048, "seed": 4}
    first, b = _round(synthetic, tmp_path, "revB.toml", **args)
    assert first.status == "verified" and not first.kept_current
    assert first.capped == ("eps23y",) and first.tolerances["eps23y"] == 300.0  # general_angular
    assert first.bounds["eps23y"] == (1.0, 300.0) and first.bounds["delta12x"] == (1.0, 100.0)
    second, c = _round(b, tmp_path, "revC.toml", **args)
    assert second.kept_current and second.status == "verified"
    assert second.tolerances == first.tolerances and _bands(c) == _bands(b)
    assert second.capped == ("eps23y",) and second.cost == second.cost_before == first.cost
    third = allocate(c, **args)
    assert third.kept_current and third.tolerances == first.tolerances
    # The bounds are the part's: the same for every revision.
    for study in (b, c):
        s, s0 = Stackup.of(study, "rss", 3.0), Stackup.of(synthetic, "rss", 3.0)
        np.testing.assert_array_equal(s.upper, s0.upper)
        np.testing.assert_array_equal(s.lower, s0.lower)


def test_the_paper_loop_settles_at_b(paper, tmp_path):
    """A -> B -> C on the shipped study (capped by its general tolerances): B allocated again
    changes no band, and the bands of low sensitivity stay within the general cap."""
    args = {"samples": 4096, "seed": 0}
    first, b = _round(paper, tmp_path, "revB.toml", **args)
    assert first.status == "verified" and first.capped == ("eps23y",)
    second, c = _round(b, tmp_path, "revC.toml", **args)
    assert second.kept_current and second.status == "verified"
    assert second.tolerances == first.tolerances and _bands(c) == _bands(b)
    general = {
        "linear": paper.allocation.general_linear,
        "angular": paper.allocation.general_angular,
    }
    for name, t in second.tolerances.items():
        assert t <= general[paper.kinds[paper.sources.index(name)]]
    # eps23y has no sensitivity: it goes to its cap, the general angular tolerance, and stays.
    assert second.tolerances["eps23y"] == first.tolerances["eps23y"] == general["angular"]


def test_the_command_line_says_continuous_and_rounded_cost_and_the_cap_once(cli, synthetic):
    args = ("--budget-x", "0.8", "--budget-y", "0.8", "--yield", "0.99", "--samples", "2048")
    text = cli("allocate", synthetic.path, *args)
    assert text.exit_code == 0, text.output
    flat = " ".join(text.output.split())
    assert re.search(r"continuous, [0-9.]+ rounded to the drawing steps \([+-][0-9.]+ %\)", flat)
    assert flat.count("no sensitivity") == 1 and "eps23y 300 arcsec" in flat
    d = json.loads(cli("allocate", synthetic.path, *args, "--json").output)
    assert d["capped"] == ["eps23y"] and d["tolerances"]["eps23y"] == 300.0
    assert d["cost_continuous"] <= d["cost_rounded"] and d["cost"] == d["cost_rounded"]
    assert d["rounded"] == d["tolerances"] and set(d["continuous"]) == set(d["bounds"])
    assert d["bounds"]["eps23y"] == [1.0, 300.0]
    assert f"{d['cost_continuous']:.4g} continuous" in flat
    lo, hi = (f"{100 * v:.3f}" for v in d["verdict_ci"])
    assert f"interval {lo} to {hi} %" in flat  # the interval the verdict was read from
    assert f"on {d['verified_samples']} machines;" in flat  # those the final run drew


def test_general_tolerances_cap_every_band_and_a_source_s_max_overrides(write_study, paper_text):
    text = re.sub(r"^general_linear = .*$", "general_linear = 40", paper_text, flags=re.M)
    text = re.sub(r"^general_angular = .*$", "general_angular = 90", text, flags=re.M)
    text = re.sub(r"^delta12x = .*$", "delta12x = { band = 10, max = 60 }", text, flags=re.M)
    text = re.sub(r"^eps12x = .*$", "eps12x = { band = 10, max = 20 }", text, flags=re.M)
    study = tolalloc.load_study(write_study(text, "general.toml"))
    s = Stackup.of(study, "rss", 3.0)
    upper = dict(zip(s.free, s.upper, strict=True))
    assert upper["delta12x"] == 60.0 and upper["eps12x"] == 20.0  # their own max
    assert upper["delta12y"] == 40.0 and upper["eps56x"] == 90.0  # the general caps
    factor = tolalloc.load_study(
        write_study(text.replace("general_linear = 40", "general_linear = 40\nloosest_factor = 3"))
    )
    s = Stackup.of(factor, "rss", 3.0)
    upper = dict(zip(s.free, s.upper, strict=True))
    assert upper["delta12y"] == 30.0 and upper["eps56x"] == 90.0  # min(3 x 10, 40); 3 x 30 = 90
    assert upper["delta15x"] == 40.0 and upper["delta12x"] == 60.0


def test_general_tolerances_default_to_100_um_and_300_arcsec_in_the_study_s_units(
    write_study, paper_text
):
    paper_text = re.sub(r"^general_(linear|angular) = .*\n", "", paper_text, flags=re.M)
    assert "general_" not in paper_text.split("[allocation]")[1].split("[")[0]
    paper = tolalloc.load_study(write_study(paper_text, "p.toml"))
    assert (paper.allocation.general_linear, paper.allocation.general_angular) == (100.0, 300.0)
    assert paper.allocation.loosest_factor is None
    text = paper_text.replace('linear = "um"', 'linear = "mm"').replace(
        'angular = "arcsec"', 'angular = "arcmin"'
    )
    other = tolalloc.load_study(write_study(text, "mm.toml"))
    assert other.allocation.general_linear == pytest.approx(0.1, rel=1e-15)
    assert other.allocation.general_angular == pytest.approx(5.0, rel=1e-15)
    assert (
        tolalloc.load_study(write_study(_no_factor(paper_text))).allocation.loosest_factor is None
    )


def test_drawing_steps_default_to_1_um_and_1_arcsec_in_the_study_s_units(write_study, paper_text):
    """A study drawn in mm once got a 1 mm default step, above its 0.1 mm general cap, and
    could not be allocated; its steps now default to 1 um and 1 arcsec, as its cap does."""
    text = re.sub(r"^(step|general)_(linear|angular) = .*\n", "", paper_text, flags=re.M)
    um = tolalloc.load_study(write_study(text, "um.toml")).allocation
    assert (um.step_linear, um.step_angular) == (1.0, 1.0)
    mm = text.replace('linear = "um"', 'linear = "mm"').replace(
        'angular = "arcsec"', 'angular = "deg"'
    )
    other = tolalloc.load_study(write_study(mm, "mm.toml")).allocation
    assert other.step_linear == pytest.approx(1e-3, rel=1e-15)
    assert other.step_angular == pytest.approx(1.0 / 3600.0, rel=1e-15)
    given = tolalloc.load_study(
        write_study(text.replace("[allocation]", "[allocation]\nstep_linear = 5"))
    )
    assert given.allocation.step_linear == 5.0  # a step the study gives is its own units'
    half = tolalloc.load_study(write_study(text.replace('angular = "arcsec"\n', ""), "h.toml"))
    assert half.units["angular"] == "arcsec" and half.allocation.step_angular == 1.0  # default


@pytest.mark.parametrize(
    "line, message",
    [
        ("general_linear = 0", "[allocation] general_linear: expected a positive number"),
        ("general_angular = 'x'", "[allocation] general_angular: expected a number"),
        ("loosest_factor = -2", "[allocation] loosest_factor: expected a positive number"),
    ],
)
def test_bad_general_tolerances_name_the_key(write_study, paper_text, line, message):
    text = _no_factor(paper_text).replace("step_angular = 1.0 ", f"step_angular = 1.0\n{line}\n# ")
    with pytest.raises(tolalloc.StudyError) as err:
        tolalloc.load_study(write_study(text, "bad.toml"))
    assert message in str(err.value)


def test_a_min_above_the_general_cap_names_the_cap(write_study, paper_text):
    text = re.sub(
        r"^delta12x = .*$",
        "delta12x = { band = 150, min = 120 }",
        _no_factor(paper_text),
        flags=re.M,
    )
    study = tolalloc.load_study(write_study(text, "min.toml"))
    with pytest.raises(tolalloc.StudyError) as err:
        Stackup.of(study, "rss", 3.0)
    assert "[allocation] general_linear (100) must exceed min (120)" in str(err.value)
    assert "[tolerances] delta12x" in str(err.value)


def test_after_calibration_the_sources_it_removes_are_capped():
    """Affine calibration takes out every x offset (a shift of the image in x) and four
    of the tilts about y (the same shift, scaled by a lever arm); eps23y moves nothing.
    Their residual terms are 1e-14 of the largest, the next smallest 1e-3 of it."""
    from conftest import PAPER

    study = tolalloc.load_study(PAPER.with_name("line_scan_paper_calibrated.toml"))
    s = Stackup.of(study, "rss", 3.0)
    capped = {n for n, c in zip(s.free, s.insensitive(), strict=True) if c}
    offsets = {f"delta{j}x" for j in ("12", "23", "34", "15", "56")}
    assert capped == offsets | {"eps12y", "eps23y", "eps15y", "eps56y"}
    effect = np.max(np.abs(s.G), axis=0) * s.upper
    kept = [e for n, e in zip(s.free, effect, strict=True) if n not in capped]
    assert min(kept) > 1e-4 * effect.max()


def test_the_result_table_and_record_from_known_bands(synthetic):
    """An AllocationResult put together by hand: the change column compares each band
    with the study's (to 1e-12), the costs are each band's reciprocal cost 10 / t, and
    to_dict carries both costs, the capped sources and the bounds as given."""
    from types import SimpleNamespace

    from tolalloc.analysis.allocation import AllocationResult

    bands = {"delta12x": 9.5, "eps15y": 10.5, "eps56y": 10.0, "delta56x": 10 + 1e-13, "eps23y": 300}
    result = AllocationResult(
        status="verified",
        method="rss",
        budget_px=(0.8, 0.9),
        yield_target=0.99,
        tolerances=bands,
        continuous={n: t * 0.99 for n, t in bands.items() if n != "eps56y"},
        cost=synthetic.cost(bands),
        cost_before=synthetic.cost(),
        surrogate_scale=0.5,
        rounded=bands,
        cost_continuous=1.0,
        cost_rounded=2.0,
        capped=("eps23y",),
        bounds={n: (1.0, 300.0 if n.startswith("eps") else 100.0) for n in bands},
        verification=SimpleNamespace(yield_=0.995, yield_ci=(0.991, 0.998), samples=1536),
        parent=synthetic,
        samples=2048,
        seed=3,
        verdict_ci=(0.989, 0.999),
    )
    df = result.to_pandas().set_index("name")
    assert df.change.to_dict() == {
        "delta12x": "tighter",
        "eps15y": "looser",
        "eps56y": "same",
        "delta56x": "same",
        "eps23y": "looser",
    }
    assert df.cost_proposed.to_dict() == pytest.approx({n: 10.0 / t for n, t in bands.items()})
    assert df.cost_current.tolist() == [1.0] * 5 and df.unit["eps15y"] == "arcsec"
    assert df.capped.to_dict() == {n: n == "eps23y" for n in bands}
    assert df.continuous_band["delta12x"] == 9.5 * 0.99 and df.continuous_band["eps56y"] == 10
    d = result.to_dict()
    assert (d["cost_continuous"], d["cost_rounded"], d["capped"]) == (1.0, 2.0, ["eps23y"])
    assert d["bounds"]["eps15y"] == [1.0, 300.0] and d["rounded"] == bands
    assert d["surrogate_budget_px"] == {"x": 0.4, "y": 0.45} and d["yield_ci"] == [0.991, 0.998]
    # the machines the final run drew and the interval its verdict read, beside the setting
    assert (d["samples"], d["verified_samples"], d["verdict_ci"]) == (2048, 1536, [0.989, 0.999])
    assert d["verified_yield"] == 0.995 and d["cost"] == pytest.approx(
        sum(10.0 / t for t in bands.values())
    )
