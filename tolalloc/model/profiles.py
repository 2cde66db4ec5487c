"""Guide-rail running errors as functions of rail position, for a block of
sampled machines. Values are in model units (mm, rad)."""

from __future__ import annotations

from functools import cache

import numpy as np
from numpy.polynomial import legendre, polynomial

from tolalloc.model.kernel_inputs import PackedRail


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
        self.parts.append(("poly", component, (legendre_to_power(coefficients),)))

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

    def packed(self, extra=None) -> PackedRail:
        """The parts as flat arrays for :func:`tolalloc.model.kernels.profile_image_error`.

        Parameters
        ----------
        extra : ndarray, shape (n, 6), optional
            Constants to add (the rail's static errors), as in :meth:`__call__`.

        The kernel merges each machine's series and bounds its curvature itself,
        machine by machine in its threads (:func:`tolalloc.model.kernels.series_and_curvature`).
        """
        kinds, comps, starts, lens, scal, tstart, tlen = [], [], [], [], [], [], []
        columns, tx, ty = [], [], []
        degree = np.full(6, -1, dtype=np.int64)
        for kind, component, data in self.parts:
            kinds.append(("poly", "periodic", "table").index(kind))
            comps.append(component)
            starts.append(sum(len(c) for c in columns))
            tstart.append(sum(len(x) for x in tx))
            if kind == "poly":
                block, k, x, y = data[0], 0.0, [], []
                degree[component] = max(degree[component], len(block) - 1)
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
        coef = np.vstack(columns) if columns else np.zeros((0, self.n))
        ints = [np.array(v, dtype=np.int64) for v in (kinds, comps, starts, lens, tstart, tlen)]
        constant = self.constant if extra is None else self.constant + extra
        sa, sb = self.s_map()
        return PackedRail(
            constant=np.ascontiguousarray(constant, dtype=float),
            kinds=ints[0],
            components=ints[1],
            coef_start=ints[2],
            coef_len=ints[3],
            wavenumber=np.array(scal, float),
            coef=np.ascontiguousarray(coef, dtype=float),
            table_x=np.concatenate([np.zeros(0), *tx]),  # a rail of constants has no parts
            table_y=np.concatenate([np.zeros(0), *ty]),
            table_start=ints[4],
            table_len=ints[5],
            s_scale=float(sa),
            s_offset=float(sb),
            poly_degree=degree,
        )


def scaled_legendre(shape_coefficients, amplitude, centre):
    """Legendre coefficients of a curve spanning exactly ``centre +- amplitude`` over [-1, 1].

    The curve's extremes are found exactly (see :func:`power_series_range`), so
    its peak-to-valley is ``2 amplitude`` and it never leaves that range.

    Parameters
    ----------
    shape_coefficients : ndarray, shape (deg, n)
        Coefficients of P_1 ... P_deg (the shape; the constant term is ignored).
    amplitude : ndarray, shape (n,)
        Half the peak-to-valley the curve is scaled to (model or drawing units).
    centre : float or ndarray, shape (n,)
        Mid-range value of the curve.

    Returns
    -------
    C : ndarray, shape (deg + 1, n)
        Legendre coefficients of P_0 ... P_deg. A flat shape (all zero) gives
        the constant ``centre``.
    """
    deg, n = shape_coefficients.shape
    C = np.vstack([np.zeros((1, n)), shape_coefficients])
    bottom, top = power_series_range(legendre_to_power(C))
    span = np.where(top > bottom, top - bottom, 1.0)
    gain = 2.0 * amplitude / span
    C = C * gain
    C[0] = centre - gain * 0.5 * (top + bottom)
    return C


def power_series_range(coefficients):
    """Exact minimum and maximum over [-1, 1] of many power series at once.

    The extremes lie at the ends or where the derivative vanishes; its roots
    come in closed form up to a quadratic and from the eigenvalues of a batch
    of companion matrices above.

    Parameters
    ----------
    coefficients : ndarray, shape (k, n)
        Power-series coefficients, constant term first, of ``n`` polynomials.

    Returns
    -------
    low, high : ndarray, shape (n,)
        Each polynomial's minimum and maximum over [-1, 1], attained values
        (the polynomial evaluated at points of [-1, 1]).
    """
    c = np.asarray(coefficients, dtype=float)
    k, n = c.shape
    derivative = c[1:] * np.arange(1, k)[:, None]
    ends = np.broadcast_to([-1.0, 1.0], (n, 2))
    s = np.concatenate([ends, _stationary_points(derivative)], axis=1)
    values = polynomial.polyval(s, c[:, :, None], tensor=False)
    return values.min(axis=1), values.max(axis=1)


def _stationary_points(d):
    """Points of [-1, 1] including every real root there of the series ``d`` (k, n).

    Returns (n, r). Complex roots and roots outside contribute clipped real
    parts, harmless extra candidates; a vanishing leading coefficient lowers
    the degree for that polynomial only.
    """
    k, n = d.shape
    if k <= 3:
        return _quadratic_roots(np.vstack([d, np.zeros((3 - k, n))]))
    out = np.empty((n, k - 1))
    full = d[-1] != 0.0
    if full.any():
        companion = np.zeros((int(full.sum()), k - 1, k - 1))
        companion[:, np.arange(1, k - 1), np.arange(k - 2)] = 1.0
        companion[:, :, -1] = -(d[:-1, full] / d[-1, full]).T
        out[full] = np.clip(np.linalg.eigvals(companion).real, -1.0, 1.0)
    if not full.all():
        lower = _stationary_points(d[:-1, ~full])
        out[~full] = np.pad(lower, ((0, 0), (0, k - 1 - lower.shape[1])), constant_values=-1.0)
    return out


def _quadratic_roots(d):
    """Candidates (n, 2) for the real roots of ``d0 + d1 s + d2 s^2`` in [-1, 1].

    The cancellation-free form: ``q = -(d1 + sign(d1) sqrt(disc)) / 2``, roots
    ``q / d2`` and ``d0 / q``; the second is the linear root when ``d2 = 0``. A
    negative discriminant is taken as zero (the vertex, a harmless candidate);
    undefined roots (no root at all) become the end -1.
    """
    d0, d1, d2 = d
    disc = np.maximum(d1 * d1 - 4.0 * d0 * d2, 0.0)
    q = -0.5 * (d1 + np.copysign(np.sqrt(disc), d1))
    with np.errstate(divide="ignore", invalid="ignore"):
        roots = np.column_stack([q / d2, d0 / q])
    return np.clip(np.where(np.isfinite(roots), roots, -1.0), -1.0, 1.0)


def legendre_to_power(C) -> np.ndarray:
    """Power-series coefficients (k, n) of Legendre series ``C`` (k, n), column by column.

    Summed term by term in a fixed order, not as a matrix product: BLAS takes a
    one-column product by another routine (gemv), whose sums run in another order,
    so that a machine's coefficients, and every number after them, depended on how
    many machines shared its batch.
    """
    M = _legendre_to_power(len(C))
    out = np.zeros(np.shape(C))
    for j in range(len(C)):
        out += M[:, j, None] * C[j]
    return out


@cache
def _legendre_to_power(k: int) -> np.ndarray:
    """Matrix taking Legendre coefficients of degree < k to power-series ones."""
    M = np.zeros((k, k))
    for j in range(k):
        column = legendre.leg2poly(np.eye(k)[j])
        M[: len(column), j] = column
    return M
