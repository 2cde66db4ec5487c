"""Each source's first-order description: its distribution, mean, half-band and
spread in drawing units, and the measured rail tables' shift of every field point.

The one place the stacks, the allocation surrogate and the report take a
source's moments from, so that the three cannot disagree. Means and standard
deviations are those of the distribution the Monte Carlo draws from (scipy's
frozen distribution), not the ones the study states: a shifted truncated
normal's mean lies between its band's centre and ``centre + shift``.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from scipy import stats

from tolalloc.analysis.sensitivity import jacobian_px
from tolalloc.study.types import Tolerance


def frozen_distribution(tol: Tolerance):
    """The scipy.stats distribution of a source's value, drawing units.

    ``shift`` moves the process: uniform, triangular and normal move whole; a
    truncated normal's parent moves and is then cut at the band's limits. The
    object is shared between the calls with the same parameters: use it, do
    not change it.
    """
    return _frozen(*_key(tol))


def _key(tol: Tolerance) -> tuple:
    """What a source's distribution depends on, hashable, and exact: zeros keep
    their sign and ints stay apart from floats (``lru_cache(typed=True)``)."""
    moved = tol.distribution in ("uniform", "triangular")  # these take no spread
    sigma = 0.0 if moved else tol.half_width / tol.coverage
    values = (tol.lower, tol.upper, tol.shift, tol.process_mean, sigma)
    signs = tuple(math.copysign(1.0, v) for v in values)
    return (tol.distribution, *values, signs)


# Freezing a scipy distribution costs about a millisecond (most of it scipy
# re-formatting docstrings), and a review asks for the same few hundreds of
# times: the stacks and the surrogate take every source's moments at every
# candidate allocation. Frozen ones are cached; the moments, cached too, come
# from scipy's shared distribution object, the very method a frozen one calls.
@lru_cache(maxsize=4096, typed=True)
def _frozen(*key):
    dist, args = _scipy(*key)
    return dist(**args)


@lru_cache(maxsize=4096, typed=True)
def _moments(*key) -> tuple[float, float]:
    dist, args = _scipy(*key)
    return float(dist.mean(**args)), float(dist.std(**args))


def _scipy(distribution, lo, hi, shift, mean, sigma, signs):
    """The scipy distribution and its parameters for a :func:`_key`."""
    if distribution == "uniform":
        return stats.uniform, {"loc": lo + shift, "scale": hi - lo}
    if distribution == "triangular":
        return stats.triang, {"c": 0.5, "loc": lo + shift, "scale": hi - lo}
    if distribution == "normal":
        return stats.norm, {"loc": mean, "scale": sigma}
    a, b = (lo - mean) / sigma, (hi - mean) / sigma
    return stats.truncnorm, {"a": a, "b": b, "loc": mean, "scale": sigma}


def mean_and_std(tol: Tolerance) -> tuple[float, float]:
    """Actual mean and standard deviation of a source's value, drawing units.

    Profiles: the mean is the band's centre (a table's measured values come from
    :func:`rail_table_shift_px`); the spread is that of the curve at one rail
    position.
    """
    if not tol.random:
        return tol.centre, 0.0
    if tol.profile == "periodic":
        return tol.centre, tol.half_width / np.sqrt(6.0)  # E[A^2] E[sin^2] = t^2/3 * 1/2
    if tol.profile == "polynomial":
        # |value - centre| <= A t with A uniform: sqrt(E[A^2] t^2) bounds the spread.
        return tol.centre, tol.half_width / np.sqrt(3.0)
    return _moments(*_key(tol))


def standard_deviation(tol: Tolerance) -> float:
    """Standard deviation of a source's value (drawing units); see :func:`mean_and_std`."""
    return mean_and_std(tol)[1]


class SourceBands(NamedTuple):
    """Per-source first-order description, each of shape (S,), drawing units.

    Attributes
    ----------
    mean : ndarray
        Actual mean of the value (zero where the study names no band).
    half : ndarray
        Half-width of the band.
    sigma : ndarray
        Standard deviation of the value.
    centre : ndarray
        Centre of the worst-case range ``centre +- half``: the mean, but for a
        truncated normal, which never leaves its band, the band's centre.
    """

    mean: np.ndarray
    half: np.ndarray
    sigma: np.ndarray
    centre: np.ndarray


def source_bands(study) -> SourceBands:
    """Mean, half-band, standard deviation and worst-case centre of every source.

    Parameters
    ----------
    study : Study

    Returns
    -------
    SourceBands
        Arrays of shape (S,) in the study's source order, drawing units.
    """
    mean, half, sigma, centre = (np.zeros(len(study.sources)) for _ in range(4))
    for i, name in enumerate(study.sources):
        tol = study.tolerances.get(name)
        if tol is None:
            continue
        mean[i], sigma[i] = mean_and_std(tol)
        half[i] = tol.half_width
        truncated = tol.random and tol.distribution == "truncnormal" and tol.profile == "constant"
        centre[i] = tol.centre if truncated else mean[i]
    return SourceBands(mean, half, sigma, centre)


def scan_positions(study, points=None) -> np.ndarray:
    """Rail position (mm) at which each point is scanned on the ideal machine, shape (m,)."""
    points = study.field_mm if points is None else points
    q, _, _ = study.model.camera_points(np.zeros((1, len(study.sources))), points)
    return q[0]


def rail_table_shift_px(study, points=None) -> np.ndarray:
    """First-order image shift (pixels) that the measured rail tables give each point.

    A ``table`` profile is a known function of rail position: at each point it
    acts as a constant error equal to the table's value where that point is
    scanned, times the point's sensitivity to that source.

    Parameters
    ----------
    study : Study
    points : ndarray, shape (m, 2), optional
        Object points ``(x, y)`` in mm; the study's field by default.

    Returns
    -------
    ndarray, shape (2, m)
        x and y shift in pixels (zero when the study has no table).
    """
    J = jacobian_px(study, points)
    q = scan_positions(study, points)
    values = np.zeros((len(study.sources), len(q)))
    for i, name in enumerate(study.sources):
        tol = study.tolerances.get(name)
        if tol is not None and tol.profile == "table":
            values[i] = np.interp(q, tol.table[:, 0], tol.table[:, 1])
    return np.einsum("dms,sm->dm", J, values)
