"""Guide-rail running errors as functions of rail position, for a block of
sampled machines. Values are in model units (mm, rad)."""

from __future__ import annotations

from functools import cache

import numpy as np
from numpy.polynomial import legendre, polynomial

#: Points along the travel at which a polynomial's range is measured when it is
#: scaled into its band; the extremes are then refined by a parabola through
#: the grid point and its neighbours.
RANGE_GRID = 129


class RailProfiles:
    """The six running errors of the rail for ``n`` machines.

    Parameters
    ----------
    n : int
        Number of machines.
    travel_mm : (float, float)
        The rail's travel; polynomials are Legendre series over it.
    """

    def __init__(self, n: int, travel_mm):
        self.n = n
        self.lo, self.hi = travel_mm
        self.parts = []  # (kind, component, data): poly (C,), periodic (a, p, k), table (x, y)
        self.constant = np.zeros((n, 6))

    def add_constant(self, component: int, values):
        self.constant[:, component] += values

    def add_polynomial(self, component: int, coefficients):
        """Legendre ``coefficients`` (deg + 1, n) over the travel mapped to [-1, 1]."""
        # Power series evaluate 3x faster than Legendre (Clenshaw) series here.
        self.parts.append(
            ("poly", component, (_legendre_to_power(len(coefficients)) @ coefficients,))
        )

    def add_periodic(self, component: int, amplitude, phase, period_mm: float):
        self.parts.append(("periodic", component, (amplitude, phase, 2.0 * np.pi / period_mm)))

    def add_table(self, component: int, position_mm, values):
        self.parts.append(("table", component, (np.asarray(position_mm), np.asarray(values))))

    @property
    def varies(self) -> bool:
        return bool(self.parts)

    def s_map(self):
        """``(a, b)`` with ``s = a q + b`` mapping the travel onto [-1, 1]."""
        return 2.0 / (self.hi - self.lo), -(self.lo + self.hi) / (self.hi - self.lo)

    def _value(self, kind, data, q):
        if kind == "poly":
            a, b = self.s_map()
            return polynomial.polyval(a * q + b, data[0][:, :, None], tensor=False)
        if kind == "periodic":
            amplitude, phase, k = data
            return amplitude[:, None] * np.sin(k * q + phase[:, None])
        return np.interp(q, *data)

    def __call__(self, q, extra=None):
        """Running errors at rail positions ``q`` (n, m), in mm and rad.

        Parameters
        ----------
        q : ndarray, shape (n, m)
        extra : ndarray, shape (n, 6), optional
            Constants to add (the rail's static errors).

        Returns
        -------
        list of 6 ndarrays
            delta x, y, z and eps x, y, z; shape (n, m) where the component
            varies along the rail, (n, 1) where it is constant per machine.
        """
        const = self.constant if extra is None else self.constant + extra
        out = [const[:, k, None] for k in range(6)]
        for kind, component, data in self.parts:
            out[component] = out[component] + self._value(kind, data, q)
        return out

    def packed(self):
        """The parts as flat arrays for :func:`tolalloc.model.kernels.profile_image_error`."""
        kinds, comps, starts, lens, scal, tstart, tlen = [], [], [], [], [], [], []
        columns, tx, ty = [], [], []
        for kind, component, data in self.parts:
            kinds.append(("poly", "periodic", "table").index(kind))
            comps.append(component)
            starts.append(sum(len(c) for c in columns))
            tstart.append(sum(len(x) for x in tx))
            if kind == "poly":
                block, k, x, y = data[0], 0.0, [], []
            elif kind == "periodic":
                block, k, x, y = np.vstack([data[0], data[1]]), data[2], [], []
            else:
                block, k, (x, y) = np.zeros((0, self.n)), 0.0, data
            columns.append(block)
            lens.append(len(block))
            scal.append(k)
            tlen.append(len(x))
            tx.append(np.asarray(x, float))
            ty.append(np.asarray(y, float))
        coef = np.ascontiguousarray(np.vstack(columns).T) if columns else np.zeros((self.n, 0))
        ints = [np.array(v, dtype=np.int64) for v in (kinds, comps, starts, lens, tstart, tlen)]
        return (
            *ints[:4],
            np.array(scal, float),
            coef,
            np.concatenate(tx),
            np.concatenate(ty),
            *ints[4:],
        )


def scaled_legendre(shape_coefficients, amplitude, centre):
    """Legendre coefficients of a curve spanning ``centre +- amplitude`` over [-1, 1].

    Parameters
    ----------
    shape_coefficients : ndarray, shape (deg, n)
        Coefficients of P_1 ... P_deg (the shape; the constant term is ignored).
    amplitude : ndarray, shape (n,)
        Half the peak-to-valley the curve is scaled to.
    centre : float
        Mid-range value of the curve.

    Returns
    -------
    C : ndarray, shape (deg + 1, n)
    """
    deg, n = shape_coefficients.shape
    C = np.vstack([np.zeros((1, n)), shape_coefficients])
    s = np.linspace(-1.0, 1.0, RANGE_GRID)
    h = polynomial.polyval(s, (_legendre_to_power(deg + 1) @ C)[:, :, None], tensor=False)
    top, bottom = _peak(h), -_peak(-h)
    span = np.where(top > bottom, top - bottom, 1.0)
    gain = 2.0 * amplitude / span
    C = C * gain
    C[0] = centre - gain * 0.5 * (top + bottom)
    return C


def _peak(h):
    """Maximum over the last axis, refined by a parabola through its neighbours."""
    n, g = h.shape
    i = np.clip(np.argmax(h, axis=1), 1, g - 2)
    rows = np.arange(n)
    left, mid, right = h[rows, i - 1], h[rows, i], h[rows, i + 1]
    curvature = left - 2.0 * mid + right
    with np.errstate(divide="ignore", invalid="ignore"):
        vertex = mid - (right - left) ** 2 / (8.0 * curvature)
    refined = np.where(curvature < 0, np.maximum(vertex, mid), mid)
    return np.maximum(refined, h.max(axis=1))


@cache
def _legendre_to_power(k: int) -> np.ndarray:
    """Matrix taking Legendre coefficients of degree < k to power-series ones."""
    M = np.zeros((k, k))
    for j in range(k):
        column = legendre.leg2poly(np.eye(k)[j])
        M[: len(column), j] = column
    return M
