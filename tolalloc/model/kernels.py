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


def threads() -> int:
    """Threads numba would use (``NUMBA_NUM_THREADS``, :func:`numba.set_num_threads`)."""
    return nb.get_num_threads()


@nb.njit(cache=True, nogil=True)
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


@nb.njit(cache=True, nogil=True)
def _compose(A, B, tmp):
    """``A = A @ B`` for affine 3x4 blocks (last rows implied)."""
    for r in range(3):
        for k in range(4):
            tmp[r, k] = A[r, 0] * B[0, k] + A[r, 1] * B[1, k] + A[r, 2] * B[2, k]
        tmp[r, 3] += A[r, 3]
    _copy(tmp, A)


@nb.njit(cache=True, nogil=True)
def _copy(src, dst):
    """``dst[...] = src`` for 3x4 blocks, by loops (slice assignment compiles slowly)."""
    for r in range(3):
        for k in range(4):
            dst[r, k] = src[r, k]


@nb.njit(cache=True, nogil=True)
def _invert(A, out):
    for r in range(3):
        for k in range(3):
            out[r, k] = A[k, r]
        out[r, 3] = -(A[0, r] * A[0, 3] + A[1, r] * A[1, 3] + A[2, r] * A[2, 3])


@nb.njit(cache=True, nogil=True)
def _identity(A):
    for r in range(3):
        for k in range(4):
            A[r, k] = 1.0 if r == k else 0.0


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
        _copy(oq, B)
    else:
        _invert(cq, A)
        _invert(cp_, B)
        _compose(B, op, tmp)


@nb.njit(cache=True, error_model="numpy")
def _points(M, d0, d1, d2, img, out_x, out_y):
    """The crossing and projection of every point for one machine (1-D rows).

    ``img`` is the :class:`~tolalloc.model.kernel_inputs.Imaging` bundle. A
    separate function on 1-D rows: inside the parallel loop's body the same
    code runs about 8x slower (it is not vectorised there).
    """
    px, py, f, k1 = img.px, img.py, img.focal_length_mm, img.k1
    x_ideal, y_ideal, d_nominal, x_origin = img.x_ideal, img.y_ideal, img.d_nominal, img.x_origin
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
def image_error(errors, chain, img):
    """Exact image error (mm) of n machines at m points.

    Parameters
    ----------
    errors : (n, 6 J)
        Error vectors, mm and rad, joint by joint.
    chain : ChainFrames
        The chain's offsets and layout (:mod:`tolalloc.model.kernel_inputs`).
    img : Imaging
        The field points, the camera and the ideal image.

    Returns ``err_x`` (object mm) and ``err_y`` (image-plane mm), each (n, m).
    """
    offsets, n_object, rail = chain.offsets, chain.n_object, chain.rail
    n, m = errors.shape[0], img.px.shape[0]
    out_x = np.empty((n, m))
    out_y = np.empty((n, m))
    scratch = np.empty((n, 8, 3, 4))
    for i in nb.prange(n):
        w = scratch[i]
        _split(errors[i], offsets, n_object, rail, w)
        A, M, tmp = w[6], w[5], w[4]
        _copy(A, M)
        _compose(M, w[7], tmp)  # M = A @ B: the map at q = 0
        L = A
        sign = 1.0 if rail < n_object else -1.0  # camera-side motion enters inverted
        _points(M, sign * L[0, 0], sign * L[1, 0], sign * L[2, 0], img, out_x[i], out_y[i])
    return out_x, out_y


# Rows of the per-machine scratch of _profile_machine: the points' B p, rail position,
# previous position and camera x, part value, series variable, done flag, the camera-side
# vector at the crossing, the rail's six errors, three angles' sines and cosines, and
# each periodic part's sin and cos of (k anchor + phase).
_WX, _WY, _WZ, _Q, _QPREV, _FPREV, _STEP, _ACC, _S = range(9)
_VALS, _SIN, _COS, _PER = 9, 15, 18, 21

#: |angle| (rad) up to which :func:`_sincos_small` sums its series: the first omitted
#: terms, x^9/9! and x^8/8!, are below 1e-21 of the result there, so the series is
#: the function to rounding. Larger angles take the library's sine and cosine.
SMALL_ANGLE = 2.0**-7
#: |phase offset| (rad) up to which :func:`_sincos_mid` sums its series (first omitted
#: terms x^13/13! and x^12/12!, relative 3e-20 at most).
MID_ANGLE = 0.125
#: The crossing solve of a point stops once its next correction is below this many
#: rounding units of the crossing's camera x (see :func:`_profile_machine`).
CONVERGED_ULPS = 8.0


@nb.njit(cache=True, nogil=True, inline="always")
def _sincos_small(x):
    """``sin x, cos x`` for ``|x| <= SMALL_ANGLE`` (the rail's pitch, yaw and roll)."""
    x2 = x * x
    s = x + x * x2 * (-1.0 / 6.0 + x2 * (1.0 / 120.0 - x2 * (1.0 / 5040.0)))
    c = 1.0 + x2 * (-0.5 + x2 * (1.0 / 24.0 - x2 * (1.0 / 720.0)))
    return s, c


@nb.njit(cache=True, nogil=True, inline="always")
def _sincos_mid(x):
    """``sin x, cos x`` for ``|x| <= MID_ANGLE`` (a periodic error's phase offset)."""
    x2 = x * x
    s = x * (
        1.0
        + x2
        * (
            -1.0 / 6.0
            + x2 * (1.0 / 120.0 + x2 * (-1.0 / 5040.0 + x2 * (1.0 / 362880.0 - x2 / 39916800.0)))
        )
    )
    c = 1.0 + x2 * (
        -0.5 + x2 * (1.0 / 24.0 + x2 * (-1.0 / 720.0 + x2 * (1.0 / 40320.0 - x2 / 3628800.0)))
    )
    return s, c


@nb.njit(cache=True, nogil=True, inline="always")
def _at(c, first, length, k):
    """``c[first + k]``, or zero past ``length`` (a series' terms above its degree)."""
    return c[first + k] if k < length else 0.0


@nb.njit(cache=True, nogil=True)
def _rail_part(kind, c, first, length, k0, k1, W, anchor, table_x, table_y, part, component):
    """Add part ``part`` of a machine's rail errors at ``W[_Q]`` to its ``component``.

    ``c[first : first + length]`` holds the part's coefficients: a series' in
    ``s = k0 q + k1``, constant first; a periodic part's amplitude and phase,
    wavenumber ``k0``; for a table, entries ``first ... first + length - 1`` of
    ``table_x``, ``table_y``. The loops over the points sit in small functions that index
    the scratch ``W`` by row (views would cost reference counting) and vectorise;
    nothing here allocates. A series is summed by Horner's rule four coefficients
    a loop (zeros above its degree change no bit). A periodic part is
    ``amplitude sin(theta + x)`` with ``theta = k anchor + phase`` and
    ``x = k (q - anchor)`` small; a point whose ``x`` exceeds :data:`MID_ANGLE`
    takes the library sine instead.
    """
    if kind == 0:
        _fill(W, _ACC, 0.0)
        for ch in range((length + 3) // 4 - 1, -1, -1):
            c0, c1 = _at(c, first, length, 4 * ch), _at(c, first, length, 4 * ch + 1)
            c2, c3 = _at(c, first, length, 4 * ch + 2), _at(c, first, length, 4 * ch + 3)
            _horner4(W, k0, k1, c0, c1, c2, c3)
    elif kind == 1:
        if _periodic(W, anchor, k0, c[first], part):
            for j in range(W.shape[1]):
                if abs(k0 * (W[_Q, j] - anchor[j])) > MID_ANGLE:
                    W[_ACC, j] = c[first] * np.sin(k0 * W[_Q, j] + c[first + 1])
    else:
        x, y = table_x[first : first + length], table_y[first : first + length]
        for j in range(W.shape[1]):
            W[_ACC, j] = _interp(W[_Q, j], x, y)
    _add(W, _ACC, _VALS + component)


@nb.njit(cache=True, nogil=True)
def _interp(x, xp, fp):
    """``np.interp(x, xp, fp)`` for one ``x``, with numpy's formula (same bits).

    numba's own ``np.interp`` costs seconds of compilation; this is a bisection.
    """
    n = xp.shape[0]
    if x <= xp[0]:
        return fp[0]
    if x >= xp[n - 1]:
        return fp[n - 1]
    lo, hi = 0, n - 1  # xp[lo] < x < xp[hi]
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if xp[mid] <= x:
            lo = mid
        else:
            hi = mid
    slope = (fp[lo + 1] - fp[lo]) / (xp[lo + 1] - xp[lo])
    return slope * (x - xp[lo]) + fp[lo]


@nb.njit(cache=True, nogil=True)
def _fill(W, row, value):
    for j in range(W.shape[1]):
        W[row, j] = value


@nb.njit(cache=True, nogil=True)
def _horner4(W, sa, sb, c0, c1, c2, c3):
    """Four Horner steps in ``s = sa q + sb``: ``acc = acc s^4 + c3 s^3 + ... + c0``."""
    for j in range(W.shape[1]):
        s = sa * W[_Q, j] + sb
        W[_ACC, j] = (((W[_ACC, j] * s + c3) * s + c2) * s + c1) * s + c0


@nb.njit(cache=True, nogil=True)
def _periodic(W, anchor, wavenumber, amplitude, part):
    """``acc = amplitude sin(theta + k (q - anchor))`` by the angle-sum rule and series.

    ``sin theta``, ``cos theta`` are rows ``_PER + 2 part`` and the next.
    Returns whether some point's offset exceeds :data:`MID_ANGLE`.
    """
    far = False
    rs, rc = _PER + 2 * part, _PER + 2 * part + 1
    for j in range(W.shape[1]):
        x = wavenumber * (W[_Q, j] - anchor[j])
        far |= abs(x) > MID_ANGLE
        sx, cx = _sincos_mid(x)
        W[_ACC, j] = amplitude * (W[rs, j] * cx + W[rc, j] * sx)
    return far


@nb.njit(cache=True, nogil=True)
def _add(W, src, dst):
    for j in range(W.shape[1]):
        W[dst, j] += W[src, j]


@nb.njit(cache=True, nogil=True)
def _angles(W, k):
    """Sines and cosines of rail angle ``k`` at every point, by series where it is small."""
    far = False
    for j in range(W.shape[1]):
        a = W[_VALS + 3 + k, j]
        far |= abs(a) > SMALL_ANGLE
        W[_SIN + k, j], W[_COS + k, j] = _sincos_small(a)
    if far:
        for j in range(W.shape[1]):
            a = W[_VALS + 3 + k, j]
            if abs(a) > SMALL_ANGLE:
                W[_SIN + k, j], W[_COS + k, j] = np.sin(a), np.cos(a)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _profile_machine(i, e, chain, img, rail, varies, anchor, trig, w8, work, passes, ox, oy):
    """Image errors ``ox``, ``oy`` (m,) of machine ``i`` with rail errors along the travel.

    The crossing of each point: a Newton step with the profile-free slope, then
    guarded secant steps, all points of the machine at once, pass by pass. A point
    stops when its next correction is within :data:`CONVERGED_ULPS` rounding units
    of camera x (or after ``passes`` evaluations), takes that last correction into
    its rail position, and is left alone by later passes: its numbers depend on
    nothing but itself. ``trig`` (2 P, m) holds the sines and cosines of the
    periodic parts' ``k anchor``; ``work`` (21 + 2 P, m) and ``w8`` (8, 3, 4) are scratch.
    """
    px, py, m = img.px, img.py, img.px.shape[0]
    _split(e, chain.offsets, chain.n_object, chain.rail, w8)
    A, B = w8[6], w8[7]
    camera_side = chain.rail >= chain.n_object
    nominal = -A[0, 0] if camera_side else A[0, 0]
    inv_nominal = 1.0 / nominal
    W = work  # rows: see the _W* constants
    scale = abs(A[0, 3])
    for j in range(m):
        W[_WX, j] = B[0, 0] * px[j] + B[0, 1] * py[j] + B[0, 3]
        W[_WY, j] = B[1, 0] * px[j] + B[1, 1] * py[j] + B[1, 3]
        W[_WZ, j] = B[2, 0] * px[j] + B[2, 1] * py[j] + B[2, 3]
        W[_Q, j] = (
            -(A[0, 0] * W[_WX, j] + A[0, 1] * W[_WY, j] + A[0, 2] * W[_WZ, j] + A[0, 3]) / nominal
        )
        scale = max(scale, abs(W[_WX, j]) + abs(W[_WY, j]) + abs(W[_WZ, j]) + abs(W[_Q, j]))
        W[_STEP, j] = np.nan
        W[_QPREV, j] = W[_FPREV, j] = 0.0
    # Near the root the camera x is rounding noise of terms up to ``scale``.
    tol = CONVERGED_ULPS * 2.220446049250313e-16 * scale * abs(inv_nominal)
    for k in range(6):
        _fill(W, _VALS + k, rail.constant[i, k])
    for k in range(3):
        if not varies[3 + k]:
            _fill(W, _SIN + k, np.sin(rail.constant[i, 3 + k]))
            _fill(W, _COS + k, np.cos(rail.constant[i, 3 + k]))
    for p in range(rail.kinds.shape[0]):
        if rail.kinds[p] == 1:  # sin and cos of k anchor + phase, by the angle-sum rule
            phase = rail.coef[i, rail.coef_start[p] + 1]
            sp, cp = np.sin(phase), np.cos(phase)
            for j in range(m):
                W[_PER + 2 * p, j] = trig[2 * p, j] * cp + trig[2 * p + 1, j] * sp
                W[_PER + 2 * p + 1, j] = trig[2 * p + 1, j] * cp - trig[2 * p, j] * sp
    # The record's fields once per machine: reading them costs reference counting.
    kinds, components, starts, lengths = rail.kinds, rail.components, rail.coef_start, rail.coef_len
    coef, constant = rail.coef[i], rail.constant[i]
    tx, ty = rail.table_x, rail.table_y
    scales = np.empty((kinds.shape[0], 2))
    for p in range(kinds.shape[0]):
        if kinds[p] == 0:
            scales[p, 0], scales[p, 1] = rail.s_scale, rail.s_offset
        else:
            scales[p, 0], scales[p, 1] = rail.wavenumber[p], 0.0
    for it in range(passes):
        for k in range(6):
            if varies[k]:
                _fill(W, _VALS + k, constant[k])
        for p in range(rail.kinds.shape[0]):
            if kinds[p] == 2:
                first, length = rail.table_start[p], rail.table_len[p]
            else:
                first, length = starts[p], lengths[p]
            k0, k1, comp = scales[p, 0], scales[p, 1], components[p]
            _rail_part(kinds[p], coef, first, length, k0, k1, W, anchor, tx, ty, p, comp)
        for k in range(3):
            if varies[3 + k]:
                _angles(W, k)
        if _crossing_pass(W, A, nominal, inv_nominal, tol, camera_side, it, it == passes - 1) == 0:
            break
    f, k1 = img.focal_length_mm, img.k1
    for j in range(m):  # the last pass left every point's errors at its rail position
        x, y, z = _rail_vector(W, j, camera_side)
        Y = A[1, 0] * x + A[1, 1] * y + A[1, 2] * z + A[1, 3]
        Z = A[2, 0] * x + A[2, 1] * y + A[2, 2] * z + A[2, 3]
        u = Y / (Z + f)
        ox[j] = -(W[_Q, j] + W[_STEP, j]) * img.d_nominal - img.x_origin - img.x_ideal[j]
        oy[j] = f * u * (1.0 + k1 * u * u) - img.y_ideal[j]


@nb.njit(cache=True, nogil=True, inline="always")
def _rail_vector(W, j, camera_side):
    """Point ``j``'s vector before ``A`` at its rail position, from the rows of ``W``."""
    s0, s1, s2 = W[_SIN, j], W[_SIN + 1, j], W[_SIN + 2, j]
    c0, c1, c2 = W[_COS, j], W[_COS + 1, j], W[_COS + 2, j]
    if camera_side:  # (Rz Ry Rx)^T (w - delta - q x)
        x, y, z = (
            W[_WX, j] - W[_VALS, j] - W[_Q, j],
            W[_WY, j] - W[_VALS + 1, j],
            W[_WZ, j] - W[_VALS + 2, j],
        )
        x, y = c2 * x + s2 * y, c2 * y - s2 * x
        x, z = c1 * x - s1 * z, c1 * z + s1 * x
        y, z = c0 * y + s0 * z, c0 * z - s0 * y
        return x, y, z
    x, y, z = W[_WX, j], W[_WY, j], W[_WZ, j]  # Rz Ry Rx w + delta + q x
    y, z = c0 * y - s0 * z, s0 * y + c0 * z
    x, z = c1 * x + s1 * z, c1 * z - s1 * x
    x, y = c2 * x - s2 * y, s2 * x + c2 * y
    return x + W[_VALS, j] + W[_Q, j], y + W[_VALS + 1, j], z + W[_VALS + 2, j]


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _crossing_pass(W, A, nominal, inv_nominal, tol, camera_side, it, last):
    """One step of every point's crossing solve at its rail position ``W[_Q]``.

    Branch-free and with few stores, so that the loop vectorises. ``W[_STEP]`` is
    NaN while a point is solving; when it stops, its last correction, and its
    rail position stays, so that later passes recompute its vector to the same
    bits. Returns how many points are still to converge.
    """
    remaining = 0
    secant_ok = it > 0
    for j in range(W.shape[1]):
        x, y, z = _rail_vector(W, j, camera_side)
        X = A[0, 0] * x + A[0, 1] * y + A[0, 2] * z + A[0, 3]
        q = W[_Q, j]
        secant = (X - W[_FPREV, j]) / (q - W[_QPREV, j])
        usable = secant_ok & (abs(secant * inv_nominal - 1.0) < 0.5)  # else rounding noise
        step = -X / (secant if usable else nominal)
        active = np.isnan(W[_STEP, j])
        stop = active & ((abs(step) <= tol) | last)
        go_on = active & ~stop
        W[_Q, j] = q + step if go_on else q
        W[_STEP, j] = step if stop else W[_STEP, j]
        W[_QPREV, j], W[_FPREV, j] = q, X
        remaining += go_on
    return remaining


@nb.njit(cache=True, nogil=True, error_model="numpy")
def profile_image_error(errors, chain, img, rail, passes, start, stop, out_x, out_y):
    """Exact image error of machines ``start ... stop - 1`` with rail errors along the travel.

    The same algorithm as :meth:`tolalloc.model.error_model.ErrorModel._camera_points_along_rail`
    (a Newton step with the profile-free slope, then guarded secant steps), but
    each point stops once converged (:func:`_profile_machine`). Serial and free
    of the GIL: callers run ranges of machines in threads (a ``parallel=True``
    loop would add seconds of compilation); each machine's numbers are the same
    whatever the range.

    Parameters
    ----------
    errors : (n, 6 J)
        Error vectors, mm and rad, with zeros at the rail's six entries.
    chain : ChainFrames
    img : Imaging
        See :func:`image_error`.
    rail : PackedRail
        The rail's errors, constant and varying (:meth:`RailProfiles.packed`).
    passes : int
        Most evaluations of the rail per point.
    start, stop : int
        The machines (rows of ``errors``) to compute.
    out_x, out_y : (n, m)
        Receive ``err_x`` (object mm) and ``err_y`` (image-plane mm) in those rows.
    """
    m, P = img.px.shape[0], rail.kinds.shape[0]
    varies = np.zeros(6, dtype=np.bool_)
    for p in range(P):
        varies[rail.components[p]] = True
    # Each point's profile-free crossing anchors the periodic parts' phases.
    anchor = np.empty(m)
    for j in range(m):
        anchor[j] = -(img.x_ideal[j] + img.x_origin) / img.d_nominal
    trig = np.empty((2 * P, m))
    for p in range(P):
        for j in range(m):
            trig[2 * p, j] = np.sin(rail.wavenumber[p] * anchor[j])
            trig[2 * p + 1, j] = np.cos(rail.wavenumber[p] * anchor[j])
    work = np.empty((_PER + 2 * P, m))
    w8 = np.empty((8, 3, 4))
    for i in range(start, stop):
        _profile_machine(
            i,
            errors[i],
            chain,
            img,
            rail,
            varies,
            anchor,
            trig,
            w8,
            work,
            passes,
            out_x[i],
            out_y[i],
        )
