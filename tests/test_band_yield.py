"""Yield against band, against a closed form and against full Monte Carlo re-runs."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TRANSLATION_SIGMA_PX, one_point_text
from scipy import stats

import tolalloc
from tolalloc.analysis.band_yield import yield_against_band
from tolalloc.errors import ParameterError


def one_point(write_study, paper_text, k_sigma=2.5):
    text = one_point_text(
        paper_text, k_sigma * TRANSLATION_SIGMA_PX, "delta12x = 10\neps12y = 10\n"
    )
    return tolalloc.load_study(write_study(text))


def test_one_normal_source_follows_the_closed_form(write_study, paper_text):
    # x error = the object's x translation exactly: yield(k) = 1 - 2 Phi(-B / (k sigma)).
    study = one_point(write_study, paper_text)
    df = yield_against_band(study, ["delta12x"], factors=(0.5, 1.0, 1.5, 2.0), samples=20000)
    expected = 1 - 2 * stats.norm.sf(2.5 / df.factor.to_numpy())
    se = np.sqrt(expected * (1 - expected) / 20000)
    assert np.all(np.abs(df["yield"].to_numpy() - expected) < 4 * se + 1e-12)
    assert df.band.tolist() == [5.0, 10.0, 15.0, 20.0]


def test_agrees_with_a_full_rerun_at_the_scaled_band(paper):
    # Same seed, same machines: the wider band's full Monte Carlo on the exact model.
    name = "eps56x"
    df = yield_against_band(paper, [name], factors=(0.5, 2.0), samples=4096, seed=4)
    for k in (0.5, 2.0):
        wide = paper.with_bands({name: k * paper.tolerances[name].half_width})
        full = tolalloc.simulate(wide, 4096, seed=4).yield_
        got = float(df[df.factor == k]["yield"].iloc[0])
        assert abs(got - full) <= 3 / 4096  # a few machines at most sit on the budget


def test_default_sources_are_the_largest_first_order_variances(paper):
    df = yield_against_band(paper, factors=(1.0,), samples=2048, top=3)
    assert set(df.name) <= {"eps56x", "eps15x", "eps15y", "eps56y", "delta15x", "delta56x"}
    assert len(df) == 3
    base = tolalloc.simulate(paper, 2048, seed=0).yield_
    assert np.allclose(df["yield"], base)  # factor 1 is the study itself


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"sources": ["delta23sx"]}, "sources"),
        ({"factors": (0.0,)}, "factors"),
        ({"samples": 0}, "samples"),
    ],
)
def test_arguments_are_checked(paper, kw, name):
    with pytest.raises(ParameterError) as err:
        yield_against_band(paper, **kw)
    assert err.value.parameter == name
