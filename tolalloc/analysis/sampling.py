"""From unit samples to machines: each source's distribution (inverse CDF) and
each rail profile's random coefficients.

The Monte Carlo engine feeds uniform random numbers and the Sobol analysis
feeds SALib's quasi-random points through the same :class:`InputSpace`, so both
see exactly the study's bands.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
from scipy import special, stats

from tolalloc.analysis.moments import frozen_distribution, standard_deviation
from tolalloc.model.profiles import RailProfiles, scaled_legendre
from tolalloc.study.types import Tolerance

# standard_deviation is re-exported for callers that still import it from here.
__all__ = ["InputSpace", "Machines", "frozen_distribution", "space_for", "standard_deviation"]


@dataclass
class Machines:
    """A block of sampled machines.

    Attributes
    ----------
    errors : ndarray, shape (n, S)
        Values constant along the rail, mm and rad, in the study's source order.
    rail : RailProfiles or None
        The rail's running errors where they vary along the travel.
    """

    errors: np.ndarray
    rail: RailProfiles | None


class InputSpace:
    """The random inputs of a study and their map from the unit hypercube.

    Attributes
    ----------
    names : list of str
        One per input: the source name, or ``source.amplitude``, ``source.c1``, ...,
        ``source.phase`` for a profile's coefficients.
    groups : list of str
        The source each input belongs to (SALib groups).
    """

    def __init__(self, study):
        self.study = study
        rail = study.chain.rail_joint
        self._rail_sources = rail.sources
        self._travel = rail.travel_mm
        self.names, self.groups, self._plan = [], [], []
        for i, name in enumerate(study.sources):
            tol = study.tolerances.get(name)
            if tol is None:
                continue
            cols = [f"{name}.{c}" for c in self._coefficient_names(tol)]
            dist = (
                frozen_distribution(tol)
                if tol.random and tol.profile in ("constant", "table")
                else None
            )
            self._plan.append((i, tol, len(self.names), dist))
            self.names += cols if len(cols) > 1 else [name] * len(cols)
            self.groups += [name] * len(cols)
        self.dimension = len(self.names)
        # Sources that share a distribution (the same frozen object) take one inverse
        # CDF call over all their columns: scipy's fixed cost per call is most of a
        # call's time on a block, and the values are elementwise, so the same bits.
        shared: dict[int, tuple] = {}
        for i, _, col, dist in self._plan:
            if dist is not None:
                _, cols, sources = shared.setdefault(id(dist), (dist, [], []))
                cols.append(col)
                sources.append(i)
        self._shared = [(dist, np.array(cols), sources) for dist, cols, sources in shared.values()]
        # Likewise polynomial profiles of one degree: one exact-extrema scaling for all.
        curves: dict[int, list] = {}
        for i, tol, col, _ in self._plan:
            if tol.random and tol.profile == "polynomial":
                curves.setdefault(tol.degree, []).append((i, col, tol))
        self._curves = list(curves.values())

    @staticmethod
    def _coefficient_names(tol: Tolerance):
        if tol.profile == "polynomial":
            return ["amplitude"] + [f"c{k}" for k in range(1, tol.degree + 1)]
        if tol.profile == "periodic":
            return ["amplitude", "phase"]
        return ["value"] if tol.random else []

    @property
    def varies_along_rail(self) -> bool:
        return any(t.profile != "constant" for _, t, _, _ in self._plan)

    def map(self, u) -> Machines:
        """Machines from unit samples ``u`` of shape (n, dimension), values in [0, 1)."""
        # Keep inverse CDFs finite: a generator may return exactly 0.
        u = np.clip(np.atleast_2d(u), 2.0**-53, 1.0 - 2.0**-53)
        n, scale = u.shape[0], self.study.scale
        errors = np.zeros((n, len(self.study.sources)))
        rail = RailProfiles(n, self._travel) if self.varies_along_rail else None
        drawn = {}  # by source index
        for dist, cols, sources in self._shared:
            drawn.update(zip(sources, _inverse_cdf(dist, u[:, cols]).T, strict=True))
        for group in self._curves:
            drawn.update(_scaled_curves(group, u))
        for i, tol, col, _ in self._plan:
            values = drawn[i] if i in drawn else self._values(tol, u, col, n)
            if rail is not None and tol.name in self._rail_sources:
                self._add_to_rail(rail, self._rail_sources.index(tol.name), tol, values, scale[i])
            else:
                errors[:, i] = values * scale[i]
        return Machines(errors, rail)

    @staticmethod
    def _values(tol: Tolerance, u, col, n):
        """Per machine: a fixed value (drawing units), or a profile's coefficients.

        Distributions (constant and table sources) are drawn in groups by :meth:`map`,
        and so are polynomials there (one call per degree); this draws one polynomial
        for :mod:`tolalloc.analysis.calibration`'s moments.
        """
        if not tol.random:
            return np.full(n, tol.centre)
        if tol.profile == "polynomial":
            return _scaled_curves([(0, col, tol)], u)[0]
        if tol.profile == "periodic":
            return tol.half_width * u[:, col], 2.0 * np.pi * u[:, col + 1]
        raise AssertionError(f"{tol.name}: a distribution is drawn in its group")  # see map

    @staticmethod
    def _add_to_rail(rail: RailProfiles, component, tol: Tolerance, values, scale):
        if tol.profile == "polynomial":
            rail.add_polynomial(component, values * scale)
        elif tol.profile == "periodic":
            amplitude, phase = values
            rail.add_constant(component, tol.centre * scale)
            rail.add_periodic(component, amplitude * scale, phase, tol.period_mm)
        else:
            rail.add_constant(component, values * scale)
            if tol.profile == "table":
                rail.add_table(component, tol.table[:, 0], tol.table[:, 1] * scale)


def _inverse_cdf(dist, u):
    """``dist.ppf(u)`` for ``u`` in (0, 1), any shape.

    A normal's is ``ndtri(u) * scale + loc``: what scipy's ``norm.ppf`` computes
    once it has checked and broadcast its arguments, which takes ten passes over a
    block and twice as long as the function itself. Called directly, the same bits.
    """
    if (
        isinstance(dist.dist, type(stats.norm))
        and not dist.args
        and set(dist.kwds) == {"loc", "scale"}
    ):
        return special.ndtri(u) * dist.kwds["scale"] + dist.kwds["loc"]
    return dist.ppf(u)


def _scaled_curves(group, u):
    """Per source of the group ``(index, column, tolerance)``, polynomial profiles of one
    degree: its Legendre coefficients, all scaled in one call (each curve by itself, so
    the same bits)."""
    n, deg = u.shape[0], group[0][2].degree
    shape = np.hstack([2.0 * u[:, c + 1 : c + 1 + deg].T - 1.0 for _, c, _ in group])
    amplitude = np.concatenate([t.half_width * u[:, c] for _, c, t in group])
    centre = np.concatenate([np.full(n, t.centre) for _, _, t in group])
    C = scaled_legendre(shape, amplitude, centre)
    return {i: C[:, k * n : (k + 1) * n] for k, (i, _, _) in enumerate(group)}


_SPACES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def space_for(study) -> InputSpace:
    """The study's input space, built once per study object (and per worker process)."""
    space = _SPACES.get(study)
    if space is None:
        space = _SPACES[study] = InputSpace(study)
    return space
