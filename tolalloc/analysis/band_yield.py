"""Yield against band: how the yield moves when one source's band is widened or
narrowed, the others held at their drawing values.

One Monte Carlo sample of machines is run through the exact model once; for
each source and band factor ``k`` its sampled deviation from the band's centre
from the process mean ``c_i`` (the band's centre plus its shift) is scaled by
``k`` (common random numbers: the same machines at every ``k``), and the change
is added to the exact errors to first order, ``E_k = E + (k - 1) J_i (v_i - c_i)``.
For a normal, uniform or triangular band this is exactly the value the wider
band would draw from the same random number; a truncated normal's cut moves
with the band instead, so there it is an approximation. The model is close to linear in one
source at a time, so this is exact to second order in that source's band while
every other source, the rail profiles and the nonlinear camera stay exact; it
costs one matrix update per source and factor instead of a Monte Carlo run.

Constant, random sources only: a rail profile's or a fixed value's band has no
such scaling, and they are skipped.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import stats

from tolalloc import arguments
from tolalloc.analysis.montecarlo import block_rng, block_sizes, pixel_errors
from tolalloc.analysis.sampling import space_for
from tolalloc.analysis.sensitivity import jacobian_px
from tolalloc.errors import ParameterError

FACTORS = (0.25, 0.5, 0.71, 1.0, 1.41, 2.0, 3.0, 4.0)


def scalable_sources(study) -> list[str]:
    """Sources whose band :func:`yield_against_band` can scale: random and constant."""
    return [
        n
        for n in study.sources
        if n in study.tolerances
        and study.tolerances[n].random
        and study.tolerances[n].profile == "constant"
    ]


def _listed(parameter: str, values) -> list:
    """``values`` as a non-empty list; a lone string or number is refused, not iterated."""
    if isinstance(values, str | bytes | dict) or not hasattr(values, "__iter__"):
        raise ParameterError(parameter, f"expected a list, got {values!r}")
    values = list(values)
    if not values:
        raise ParameterError(parameter, "expected at least one entry, got none")
    return values


def yield_against_band(
    study,
    sources: list[str] | None = None,
    factors=FACTORS,
    samples: int = 8192,
    seed: int = 0,
    top: int = 5,
) -> pd.DataFrame:
    """The yield with one source's band scaled by each factor, the rest as drawn.

    Parameters
    ----------
    study : Study
        The loaded study.
    sources : list of str, optional
        Sources to vary; default the ``top`` scalable sources by their largest
        first-order variance over the field (``(J sigma)^2``, in pixels).
    factors : sequence of float
        Band factors, each > 0 (1 is the drawing's band).
    samples : int
        Machines in the common sample.
    seed : int
        Seeds the sample's blocks as :func:`~tolalloc.analysis.montecarlo.simulate` does.
    top : int
        How many sources when ``sources`` is not given.

    Returns
    -------
    DataFrame
        One row per source and factor: ``name``, ``factor``, ``band`` (the
        scaled half-band, drawing units), ``unit``, ``yield``, ``yield_low``,
        ``yield_high`` (95 % Wilson interval).
    """
    arguments.study(study)
    samples = arguments.sample_count("samples", samples)
    seed = arguments.seed("seed", seed)
    factors = np.array(
        [arguments.positive_number("factors", k) for k in _listed("factors", factors)]
    )
    allowed = scalable_sources(study)
    if sources is None:
        sources = _ranked(study, allowed)[: arguments.positive_int("top", top)]
    for name in _listed("sources", sources):
        if name not in allowed:
            raise ParameterError(
                "sources", f"{name!r} is not a random constant source of this study"
            )
    index = [study.sources.index(n) for n in sources]
    J = jacobian_px(study)[:, :, index]  # (2, m, k)
    budget = np.array([study.budget.x_px, study.budget.y_px])[:, None]
    within = np.zeros((len(sources), len(factors)), dtype=np.int64)
    space = space_for(study)
    for b, size in enumerate(block_sizes(samples)):
        u = block_rng(seed, b).random((size, space.dimension))
        machines = space.map(u)
        errors = pixel_errors(study, machines)  # (2, n, m)
        for j, (i, name) in enumerate(zip(index, sources, strict=True)):
            deviation = machines.errors[:, i] / study.scale[i] - study.tolerances[name].process_mean
            step = J[:, None, :, j] * deviation[None, :, None]  # (2, n, m)
            for f, k in enumerate(factors):
                worst = np.abs(errors + (k - 1.0) * step).max(axis=2)
                within[j, f] += int(np.all(worst <= budget, axis=0).sum())
    return _table(study, sources, factors, within, samples)


def _ranked(study, names):
    J = jacobian_px(study)
    sigma = {n: _sigma(study, n) for n in names}
    score = {n: float(np.max((J[:, :, study.sources.index(n)] * sigma[n]) ** 2)) for n in names}
    return sorted(names, key=lambda n: -score[n])


def _sigma(study, name):
    from tolalloc.analysis.moments import standard_deviation

    return standard_deviation(study.tolerances[name])


def _table(study, sources, factors, within, samples):
    rows = []
    for j, name in enumerate(sources):
        half = study.tolerances[name].half_width
        for f, k in enumerate(factors):
            ci = stats.binomtest(int(within[j, f]), samples).proportion_ci(0.95, "wilson")
            rows.append(
                {
                    "name": name,
                    "factor": float(k),
                    "band": half * float(k),
                    "unit": study.drawing_units(name),
                    "yield": within[j, f] / samples,
                    "yield_low": ci.low,
                    "yield_high": ci.high,
                }
            )
    return pd.DataFrame(rows)
