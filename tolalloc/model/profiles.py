"""Guide-rail running errors as functions of rail position, for a block of
sampled machines. Values are in model units (mm, rad)."""

from __future__ import annotations

from functools import cache

import numpy as np
from numpy.polynomial import legendre, polynomial

from tolalloc.model.kernel_inputs import S_MARGIN, SERIES_BOUND, PackedRail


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
        """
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
        constant = self.constant if extra is None else self.constant + extra
        sa, sb = self.s_map()
        terms, degree = self._merged_series(constant)
        return PackedRail(
            constant=np.ascontiguousarray(constant, dtype=float),
            kinds=ints[0],
            components=ints[1],
            coef_start=ints[2],
            coef_len=ints[3],
            wavenumber=np.array(scal, float),
            coef=coef,
            table_x=np.concatenate([np.zeros(0), *tx]),  # a rail of constants has no parts
            table_y=np.concatenate([np.zeros(0), *ty]),
            table_start=ints[4],
            table_len=ints[5],
            s_scale=float(sa),
            s_offset=float(sb),
            poly=np.ascontiguousarray(terms.transpose(2, 0, 1)),
            poly_degree=degree,
            curvature=self._curvature(terms, degree, constant),
        )

    def _curvature(self, terms, degree, constant):
        """``(n, 2)``: ``a, b`` with ``a size + b >= |v''|``, ``v`` a point's camera-side vector.

        ``v`` is ``R(eps) w + delta + q x`` (object rides) or ``R(eps)^T (w - delta - q x)``
        (camera rides). With ``R`` a product of rotations, ``|(R w)''| <= |w| (sum |eps''|
        + (sum |eps'|)^2)``, and the rest adds ``2 sum |eps'| (sum |delta'| + 1) + sum
        |delta''|``; ``size`` bounds ``|w| + |q|`` and ``sum |delta|`` is added to it.
        Each sum is of per-part bounds over ``|s| <= SERIES_BOUND + S_MARGIN``: a series'
        from its absolute coefficients (``terms``, see :meth:`_merged_series`), a sine's
        from its amplitude; a table's slope jumps, so any table makes the bound infinite.
        Summed term by term in a fixed order, so that a machine's bound does not depend
        on the others.
        """
        sa, rho = self.s_map()[0], SERIES_BOUND + S_MARGIN
        d0, d1, d2, e1, e2 = (np.zeros(self.n) for _ in range(5))
        for k in range(6):
            m0, m1, m2 = np.abs(constant[:, k]), 0.0, 0.0
            if degree[k] >= 0:
                m0, m1, m2 = np.zeros(self.n), np.zeros(self.n), np.zeros(self.n)
                for d in range(degree[k] + 1):
                    c = np.abs(terms[k, d])
                    m0 += c * rho**d
                    m1 += c * (d * rho ** max(d - 1, 0) * sa)
                    m2 += c * (d * (d - 1) * rho ** max(d - 2, 0) * sa * sa)
            if k < 3:
                d0, d1, d2 = d0 + m0, d1 + m1, d2 + m2
            else:
                e1, e2 = e1 + m1, e2 + m2
        for kind, component, data in self.parts:
            if kind == "table":
                return np.full((self.n, 2), np.inf)
            if kind == "periodic":
                a, k = np.abs(data[0]), data[2]
                if component < 3:
                    d0, d1, d2 = d0 + a, d1 + a * k, d2 + a * k * k
                else:
                    e1, e2 = e1 + a * k, e2 + a * k * k
        a = e2 + e1 * e1
        return np.column_stack([a, d0 * a + 2.0 * e1 * (d1 + 1.0) + d2])

    def _merged_series(self, constant):
        """Per component and power, each machine's series parts summed and the
        component's constant added: ``terms`` (6, D + 1, n), and the degrees (6,),
        -1 for a component without a series.

        Machines last, so that each sum runs over contiguous rows; ``poly`` of
        :class:`~tolalloc.model.kernel_inputs.PackedRail` is its transpose.
        """
        degree = np.full(6, -1, dtype=np.int64)
        for kind, component, data in self.parts:
            if kind == "poly":
                degree[component] = max(degree[component], len(data[0]) - 1)
        terms = np.zeros((6, max(int(degree.max()), 0) + 1, self.n))
        for kind, component, data in self.parts:
            if kind == "poly":
                terms[component, : len(data[0])] += data[0]
        for k in np.flatnonzero(degree >= 0):
            terms[k, 0] += constant[:, k]
        return terms, degree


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
