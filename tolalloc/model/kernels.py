"""The exact model's hot path as one fused numba kernel.

For every machine: compose the chain's transforms (the same convention as
:mod:`tolalloc.model.transforms` and :meth:`tolalloc.model.chain.Chain.object2camera_affine`),
then for every field point solve the view-plane crossing in closed form and
project. Parallel over machines; each machine's numbers are computed the same
way whatever the batch, so results never depend on chunking or threads.

numba earns its place here: the numpy version of the same closed form makes a
dozen passes over (n, m) temporaries and runs several times slower than this
kernel (``python -m tolalloc.bench`` measures both against a matrix product).
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def _joint(e, o, out):
    """``out = Trans(o + delta) @ Rz @ Ry @ Rx`` for a joint's errors ``e`` (6,)."""
    c0, s0, c1, s1, c2, s2 = (
        np.cos(e[3]),
        np.sin(e[3]),
        np.cos(e[4]),
        np.sin(e[4]),
        np.cos(e[5]),
        np.sin(e[5]),
    )
    c, s = (c0, c1, c2), (s0, s1, s2)
    out[0, 0] = c[1] * c[2]
    out[0, 1] = s[0] * s[1] * c[2] - c[0] * s[2]
    out[0, 2] = c[0] * s[1] * c[2] + s[0] * s[2]
    out[1, 0] = c[1] * s[2]
    out[1, 1] = s[0] * s[1] * s[2] + c[0] * c[2]
    out[1, 2] = c[0] * s[1] * s[2] - s[0] * c[2]
    out[2, 0] = -s[1]
    out[2, 1] = s[0] * c[1]
    out[2, 2] = c[0] * c[1]
    for r in range(3):
        out[r, 3] = o[r] + e[r]


@nb.njit(cache=True, inline="always")
def _compose(A, B, tmp):
    """``A = A @ B`` for affine 3x4 blocks (last rows implied)."""
    for r in range(3):
        for k in range(4):
            tmp[r, k] = A[r, 0] * B[0, k] + A[r, 1] * B[1, k] + A[r, 2] * B[2, k]
        tmp[r, 3] += A[r, 3]
    A[:, :] = tmp


@nb.njit(cache=True, inline="always")
def _invert(A, out):
    for r in range(3):
        for k in range(3):
            out[r, k] = A[k, r]
        out[r, 3] = -(A[0, r] * A[0, 3] + A[1, r] * A[1, 3] + A[2, r] * A[2, 3])


@nb.njit(cache=True, inline="always")
def _identity(A):
    A[:, :] = 0.0
    for r in range(3):
        A[r, r] = 1.0


@nb.njit(cache=True)
def _branch(e, offsets, start, stop, rail, pre, post, E, tmp):
    """``pre`` and ``post`` of a branch around the rail translation (see chain.py).

    No allocation here: this runs once per machine and branch.
    """
    _identity(pre)
    _identity(post)
    after = False
    for j in range(start, stop):
        if j == rail:
            for r in range(3):
                pre[r, 3] += (
                    pre[r, 0] * offsets[j, 0]
                    + pre[r, 1] * offsets[j, 1]
                    + pre[r, 2] * offsets[j, 2]
                )
            _joint(e[6 * j : 6 * j + 6], offsets[-1], post)  # the last row of offsets is zero
            after = True
        else:
            _joint(e[6 * j : 6 * j + 6], offsets[j], E)
            _compose(post if after else pre, E, tmp)


@nb.njit(cache=True)
def _split(e, offsets, n_object, rail, w):
    """The object-to-camera map of one machine around the rail, into ``w[6]``, ``w[7]``.

    With rail errors ``E`` (zero in ``e``, so only the frames): object rides,
    ``p_camera = A @ (q x + E @ B @ p)``; camera rides,
    ``p_camera = A @ E^-1 @ (B @ p - q x)``, with ``A = w[6]``, ``B = w[7]``
    (see :meth:`tolalloc.model.chain.Chain.rail_split`). ``w`` is (8, 3, 4) scratch.
    """
    J = offsets.shape[0] - 1
    op, oq, cp_, cq, E, tmp, A, B = w[0], w[1], w[2], w[3], w[4], w[5], w[6], w[7]
    _branch(e, offsets, 0, n_object, rail, op, oq, E, tmp)
    _branch(e, offsets, n_object, J, rail, cp_, cq, E, tmp)
    if rail < n_object:
        _invert(cp_, A)
        _compose(A, op, tmp)
        B[:, :] = oq
    else:
        _invert(cq, A)
        _invert(cp_, B)
        _compose(B, op, tmp)


@nb.njit(cache=True, error_model="numpy")
def _points(M, d0, d1, d2, px, py, f, k1, x_ideal, y_ideal, d_nominal, x_origin, out_x, out_y):
    """The crossing and projection of every point for one machine (1-D rows).

    A separate function on 1-D rows: inside the parallel loop's body the same
    code runs about 8x slower (it is not vectorised there).
    """
    inv_d0 = 1.0 / d0
    m00, m01, m03 = M[0, 0], M[0, 1], M[0, 3]
    m10, m11, m13 = M[1, 0], M[1, 1], M[1, 3]
    m20, m21, m23 = M[2, 0], M[2, 1], M[2, 3] + f
    for j in range(px.shape[0]):
        q = -(m00 * px[j] + m01 * py[j] + m03) * inv_d0
        u = (m10 * px[j] + m11 * py[j] + m13 + q * d1) / (m20 * px[j] + m21 * py[j] + m23 + q * d2)
        out_x[j] = -q * d_nominal - x_origin - x_ideal[j]
        out_y[j] = f * u * (1.0 + k1 * u * u) - y_ideal[j]


@nb.njit(parallel=True, cache=True, error_model="numpy")
def image_error(
    errors, offsets, n_object, rail, px, py, f, k1, x_ideal, y_ideal, d_nominal, x_origin
):
    """Exact image error (mm) of n machines at m points.

    Parameters
    ----------
    errors : (n, 6 J)
        Error vectors, mm and rad, joint by joint.
    offsets : (J + 1, 3)
        Joint offsets, mm, and a last row of zeros.
    px, py : (m,)
        Object points, mm.

    Returns ``err_x`` (object mm) and ``err_y`` (image-plane mm), each (n, m).
    """
    n, m = errors.shape[0], px.shape[0]
    out_x = np.empty((n, m))
    out_y = np.empty((n, m))
    scratch = np.empty((n, 8, 3, 4))
    for i in nb.prange(n):
        w = scratch[i]
        _split(errors[i], offsets, n_object, rail, w)
        A, M, tmp = w[6], w[5], w[4]
        M[:, :] = A
        _compose(M, w[7], tmp)  # M = A @ B: the map at q = 0
        L = A
        sign = 1.0 if rail < n_object else -1.0  # camera-side motion enters inverted
        _points(
            M,
            sign * L[0, 0],
            sign * L[1, 0],
            sign * L[2, 0],
            px,
            py,
            f,
            k1,
            x_ideal,
            y_ideal,
            d_nominal,
            x_origin,
            out_x[i],
            out_y[i],
        )
    return out_x, out_y


@nb.njit(cache=True, inline="always")
def _rotate(c, s, x, y, z, inverse):
    """``Rz @ Ry @ Rx`` (or its transpose) applied to ``(x, y, z)``; c, s: cosines, sines."""
    if inverse:
        x, y = c[2] * x + s[2] * y, c[2] * y - s[2] * x
        x, z = c[1] * x - s[1] * z, c[1] * z + s[1] * x
        y, z = c[0] * y + s[0] * z, c[0] * z - s[0] * y
        return x, y, z
    y, z = c[0] * y - s[0] * z, s[0] * y + c[0] * z
    x, z = c[1] * x + s[1] * z, c[1] * z - s[1] * x
    x, y = c[2] * x - s[2] * y, s[2] * x + c[2] * y
    return x, y, z


@nb.njit(cache=True)
def _rail_values(i, q, const, profile, out):
    """The rail's six errors of machine ``i`` at rail position ``q`` into ``out``.

    ``profile`` is :meth:`tolalloc.model.profiles.RailProfiles.packed` with the
    travel's ``s = sa q + sb`` map appended.
    """
    kinds, comps, cstart, clen, scal, coef, tx, ty, tstart, tlen, sa, sb = profile
    for k in range(6):
        out[k] = const[i, k]
    for p in range(kinds.shape[0]):
        if kinds[p] == 0:  # power series in s over the travel, Horner
            s = sa * q + sb
            v = coef[i, cstart[p] + clen[p] - 1]
            for k in range(clen[p] - 2, -1, -1):
                v = v * s + coef[i, cstart[p] + k]
        elif kinds[p] == 1:  # amplitude * sin(k q + phase)
            v = coef[i, cstart[p]] * np.sin(scal[p] * q + coef[i, cstart[p] + 1])
        else:
            a, b = tstart[p], tstart[p] + tlen[p]
            v = np.interp(q, tx[a:b], ty[a:b])
        out[comps[p]] += v


@nb.njit(parallel=True, cache=True, error_model="numpy")
def profile_image_error(
    errors,
    offsets,
    n_object,
    rail,
    px,
    py,
    f,
    k1,
    x_ideal,
    y_ideal,
    d_nominal,
    x_origin,
    const,
    profile,
    steps,
):
    """Exact image error with rail errors that vary along the travel.

    The same algorithm as :meth:`tolalloc.model.error_model.ErrorModel._camera_points_along_rail`
    (a Newton step with the profile-free slope, then guarded secant steps), one
    machine and point at a time. ``errors`` has zeros at the rail's six entries;
    ``const`` and the packed parts (:meth:`tolalloc.model.profiles.RailProfiles.packed`)
    give the rail's errors.
    """
    n, m = errors.shape[0], px.shape[0]
    out_x = np.empty((n, m))
    out_y = np.empty((n, m))
    scratch = np.empty((n, 8, 3, 4))
    varies = np.zeros(6, dtype=np.bool_)
    comps = profile[1]
    for p in range(comps.shape[0]):
        varies[comps[p]] = True
    camera_side = rail >= n_object
    for i in nb.prange(n):
        w8 = scratch[i]
        _split(errors[i], offsets, n_object, rail, w8)
        A, B = w8[6], w8[7]
        nominal = -A[0, 0] if camera_side else A[0, 0]
        vals = np.empty(6)
        c = np.cos(const[i, 3:])
        s = np.sin(const[i, 3:])
        for j in range(m):
            wx = B[0, 0] * px[j] + B[0, 1] * py[j] + B[0, 3]
            wy = B[1, 0] * px[j] + B[1, 1] * py[j] + B[1, 3]
            wz = B[2, 0] * px[j] + B[2, 1] * py[j] + B[2, 3]
            q_prev = -(A[0, 0] * wx + A[0, 1] * wy + A[0, 2] * wz + A[0, 3]) / nominal
            q = q_prev
            f_prev = 0.0
            for it in range(steps + 1):
                _rail_values(i, q, const, profile, vals)
                for k in range(3):
                    if varies[3 + k]:
                        c[k], s[k] = np.cos(vals[3 + k]), np.sin(vals[3 + k])
                if camera_side:
                    x, y, z = _rotate(c, s, wx - vals[0] - q, wy - vals[1], wz - vals[2], True)
                else:
                    x, y, z = _rotate(c, s, wx, wy, wz, False)
                    x, y, z = x + vals[0] + q, y + vals[1], z + vals[2]
                X = A[0, 0] * x + A[0, 1] * y + A[0, 2] * z + A[0, 3]
                if it == steps:
                    Y = A[1, 0] * x + A[1, 1] * y + A[1, 2] * z + A[1, 3]
                    Z = A[2, 0] * x + A[2, 1] * y + A[2, 2] * z + A[2, 3]
                    u = Y / (Z + f)
                    out_x[i, j] = -q * d_nominal - x_origin - x_ideal[j]
                    out_y[i, j] = f * u * (1.0 + k1 * u * u) - y_ideal[j]
                    break
                slope = nominal
                if it > 0:
                    secant = (X - f_prev) / (q - q_prev)
                    if abs(secant / nominal - 1.0) < 0.5:  # else rounding noise near convergence
                        slope = secant
                q_prev, f_prev = q, X
                q = q - X / slope
    return out_x, out_y
