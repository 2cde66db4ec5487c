"""The exact model's hot path as one fused numba kernel.

For every machine: compose the chain's transforms (the same convention as
:mod:`tolalloc.model.transforms` and :meth:`tolalloc.model.chain.Chain.object2camera_affine`),
then for every field point solve the view-plane crossing in closed form and
project. Parallel over machines; each machine's numbers are computed the same
way whatever the batch, so results never depend on chunking or threads.

numba earns its place here: the numpy version of the same closed form makes a
dozen passes over (n, m) temporaries and runs several times slower than this
kernel (``python -m tolalloc.bench`` measures both against a matrix product).

With rail errors that vary along the travel (:func:`profile_image_error`) the
crossing is solved by Newton's method with the exact derivative: the profiles'
derivatives in closed form (series, sines, tables' slopes) and forward-mode
differentiation through the rail's rotations. It starts with a step on a
first-order model of the rail (:func:`_guess`), which decides nothing; the last
exact step is taken to first order into the camera y and z as well, so a point
stops as soon as a bound on the error left after that step is below its own
tolerance: one exact evaluation of the rail on the paper's (two without the
first-order step; the earliest kernel needed three or four).
"""

from __future__ import annotations

import os

# OpenMP, numba's threading layer here, keeps its threads spinning after each parallel
# region unless told otherwise; right after a closed-form call they took the cores from
# the threads that run the profile kernel (12.7 against 11.1 ms for 10^4 machines on two
# threads, the closed form unchanged at 2.3 ms). Read when OpenMP loads, at the first
# parallel kernel; a setting of the user's wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numba as nb  # noqa: E402
import numpy as np  # noqa: E402

from tolalloc.model.kernel_inputs import S_MARGIN, SERIES_BOUND  # noqa: E402

#: The options of every helper the kernels call, all of them set. numba hands a
#: caller's ``fastmath`` and ``error_model`` on to a helper that leaves them unset,
#: and a helper compiled first for one caller serves every caller after, from the
#: cache too: the profile kernel's bits depended on which kernel a process had run
#: first. ``_nrt=False``: the helpers allocate nothing, and counting references to
#: the views they take cost the profile kernel about 1 us a machine.
_HELPER = {"cache": True, "nogil": True, "fastmath": False, "error_model": "numpy", "_nrt": False}


def riding_camera(chain):
    """``camera`` of :func:`profile_image_error` for ``chain`` (ChainFrames): True where the
    camera rides the rail, None where the object does (a type: one compilation each)."""
    return True if chain.rail >= chain.n_object else None


def threads() -> int:
    """Threads numba would use (``NUMBA_NUM_THREADS``, :func:`numba.set_num_threads`)."""
    return nb.get_num_threads()


def use_one_thread() -> None:
    """Run this thread's kernels on one thread (numba's setting is per thread).

    For threads that already run side by side, one block each: a kernel that
    split its machines again would only add threads that wait on the same cores.
    """
    nb.set_num_threads(1)


@nb.njit(**_HELPER)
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


@nb.njit(**_HELPER)
def _compose(A, B, tmp):
    """``A = A @ B`` for affine 3x4 blocks (last rows implied)."""
    for r in range(3):
        for k in range(4):
            tmp[r, k] = A[r, 0] * B[0, k] + A[r, 1] * B[1, k] + A[r, 2] * B[2, k]
        tmp[r, 3] += A[r, 3]
    _copy(tmp, A)


@nb.njit(**_HELPER)
def _copy(src, dst):
    """``dst[...] = src`` for 3x4 blocks, by loops (slice assignment compiles slowly)."""
    for r in range(3):
        for k in range(4):
            dst[r, k] = src[r, k]


@nb.njit(**_HELPER)
def _invert(A, out):
    for r in range(3):
        for k in range(3):
            out[r, k] = A[k, r]
        out[r, 3] = -(A[0, r] * A[0, 3] + A[1, r] * A[1, 3] + A[2, r] * A[2, 3])


@nb.njit(**_HELPER)
def _identity(A):
    for r in range(3):
        for k in range(4):
            A[r, k] = 1.0 if r == k else 0.0


@nb.njit(**_HELPER)
def _branch(e, offsets, start, stop, rail, pre, post, E, tmp, rail_errors):
    """``pre`` and ``post`` of a branch around the rail translation (see chain.py).

    Without ``rail_errors`` the rail's own entries of ``e`` are not read (the
    profile path applies them point by point). No allocation here: this runs once
    per machine and branch.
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
            if rail_errors:
                _joint(e[6 * j : 6 * j + 6], offsets[-1], post)  # the last row of offsets is zero
            else:
                _identity(post)  # what _joint gives for zeros, bit for bit, without 6 sines
            after = True
        else:
            _joint(e[6 * j : 6 * j + 6], offsets[j], E)
            _compose(post if after else pre, E, tmp)


@nb.njit(**_HELPER)
def _split(e, offsets, n_object, rail, w, rail_errors):
    """The object-to-camera map of one machine around the rail, into ``w[6]``, ``w[7]``.

    With rail errors ``E`` (zero in ``e``, so only the frames): object rides,
    ``p_camera = A @ (q x + E @ B @ p)``; camera rides,
    ``p_camera = A @ E^-1 @ (B @ p - q x)``, with ``A = w[6]``, ``B = w[7]``
    (see :meth:`tolalloc.model.chain.Chain.rail_split`). ``w`` is (8, 3, 4) scratch;
    ``rail_errors``: whether the rail's entries of ``e`` count (see :func:`_branch`).
    """
    J = offsets.shape[0] - 1
    op, oq, cp_, cq, E, tmp, A, B = w[0], w[1], w[2], w[3], w[4], w[5], w[6], w[7]
    origin = np.int64(0)  # not the literal 0, for which numba would compile _branch again
    _branch(e, offsets, origin, n_object, rail, op, oq, E, tmp, rail_errors)
    _branch(e, offsets, n_object, J, rail, cp_, cq, E, tmp, rail_errors)
    if rail < n_object:
        _invert(cp_, A)
        _compose(A, op, tmp)
        _copy(oq, B)
    else:
        _invert(cq, A)
        _invert(cp_, B)
        _compose(B, op, tmp)


@nb.njit(**_HELPER)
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
        _split(errors[i], offsets, n_object, rail, w, True)
        A, M, tmp = w[6], w[5], w[4]
        _copy(A, M)
        _compose(M, w[7], tmp)  # M = A @ B: the map at q = 0
        L = A
        sign = 1.0 if rail < n_object else -1.0  # camera-side motion enters inverted
        _points(M, sign * L[0, 0], sign * L[1, 0], sign * L[2, 0], img, out_x[i], out_y[i])
    return out_x, out_y


# Rows of the scratch of _profile_machine, a column per point:
# the point's B p, its rail position and anchor (its crossing on the error-free
# machine), its solved crossing (rail position, NaN until solved, camera y and z), the
# size of the terms of its camera x (see _newton), a component's value and derivative
# before a periodic part is added, the rail's six errors
# and their derivatives along the rail, the three angles' sines and cosines, and each
# periodic part's sin and cos of (k anchor + phase).
_WX, _WY, _WZ, _Q, _ANCHOR, _QF, _YF, _ZF, _SIZE, _ACC, _ACCD = range(11)
_VALS, _DERS, _SIN, _COS, _PER = 11, 17, 23, 26, 29

#: |angle| (rad) up to which :func:`_sincos_small` sums its series: the first omitted
#: terms, x^9/9! and x^8/8!, are below 1e-21 of the result there, so the series is
#: the function to rounding. Larger angles take the library's sine and cosine.
SMALL_ANGLE = 2.0**-7
#: |phase offset| (rad) up to which :func:`_sincos_mid` sums its series (first omitted
#: terms x^13/13! and x^12/12!, relative 3e-20 at most).
MID_ANGLE = 0.125
#: A point's crossing is solved once the error left after its last Newton step is
#: below this many rounding units of its camera x (see :func:`_newton`).
CONVERGED_ULPS = 8.0
#: Passes taken by the vectorised step (:func:`_newton`); a point still unsolved after
#: them goes on by :func:`_newton_bracketed`, in a second call of the kernel. The paper's
#: rail needs two, rarely five.
FAST_PASSES = 8


@nb.njit(cache=True, nogil=True, inline="always")
def _sincos_small(x):
    """``sin x, cos x`` for ``|x| <= SMALL_ANGLE`` (the rail's pitch, yaw and roll)."""
    x2 = x * x
    s = x + x * x2 * (-1.0 / 6.0 + x2 * (1.0 / 120.0 - x2 * (1.0 / 5040.0)))
    c = 1.0 + x2 * (-0.5 + x2 * (1.0 / 24.0 - x2 * (1.0 / 720.0)))
    return s, c


@nb.njit(cache=True, nogil=True, inline="always")
def _sincos_mid(x):
    """``sin x, cos x`` for ``|x| <= MID_ANGLE`` (a periodic error's phase offset).

    Constant reciprocals, not divisions: a division does not vectorise as cheaply,
    and the last terms are far below rounding of the result anyway.
    """
    x2 = x * x
    s = x * (
        1.0
        + x2
        * (
            -1.0 / 6.0
            + x2
            * (1.0 / 120.0 + x2 * (-1.0 / 5040.0 + x2 * (1.0 / 362880.0 - x2 * (1.0 / 39916800.0))))
        )
    )
    c = 1.0 + x2 * (
        -0.5
        + x2 * (1.0 / 24.0 + x2 * (-1.0 / 720.0 + x2 * (1.0 / 40320.0 - x2 * (1.0 / 3628800.0))))
    )
    return s, c


@nb.njit(**_HELPER)
def _interp_slope(x, xp, fp):
    """``np.interp(x, xp, fp)`` for one ``x``, with numpy's formula (same bits), and its slope.

    The slope is the segment's (zero beyond the ends, where the table is held
    constant). numba's own ``np.interp`` costs seconds of compilation; this is a bisection.
    """
    n = xp.shape[0]
    if x <= xp[0]:
        return fp[0], 0.0
    if x >= xp[n - 1]:
        return fp[n - 1], 0.0
    lo, hi = 0, n - 1  # xp[lo] < x < xp[hi]
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if xp[mid] <= x:
            lo = mid
        else:
            hi = mid
    slope = (fp[lo + 1] - fp[lo]) / (xp[lo + 1] - xp[lo])
    return slope * (x - xp[lo]) + fp[lo], slope


@nb.njit(**_HELPER)
def _interp(x, xp, fp):
    """``np.interp(x, xp, fp)`` for one ``x`` (see :func:`_interp_slope`)."""
    return _interp_slope(x, xp, fp)[0]


@nb.njit(**_HELPER)
def _fill(W, row, value):
    for j in range(W.shape[1]):
        W[row, j] = value


@nb.njit(cache=True, nogil=True, inline="always")
def _horner4(W, k, sa, sb, c0, c1, c2, c3, fresh):
    """Four Horner steps of component ``k``'s series in ``s = sa q + sb`` and of its
    q-derivative: ``p = p s^4 + c3 s^3 + ... + c0`` (``p = 0`` if ``fresh``)."""
    v, d = _VALS + k, _DERS + k
    for j in range(W.shape[1]):
        s = sa * W[_Q, j] + sb
        p = 0.0 if fresh else W[v, j]
        dp = 0.0 if fresh else W[d, j]
        dp = dp * s + sa * p
        p = p * s + c3
        dp = dp * s + sa * p
        p = p * s + c2
        dp = dp * s + sa * p
        p = p * s + c1
        dp = dp * s + sa * p
        p = p * s + c0
        W[v, j] = p
        W[d, j] = dp


@nb.njit(cache=True, nogil=True, inline="always")
def _at(c, k, d, length):
    """``c[k, d]``, or zero past ``length`` (a series' terms above its degree)."""
    return c[k, d] if d < length else 0.0


@nb.njit(cache=True, nogil=True, inline="always")
def _series(W, k, c, length, sa, sb):
    """Component ``k`` and its derivative from a machine's merged power series in
    ``s = sa q + sb``, coefficients ``c[k, :length]``, constant first (see
    :func:`_machine_series`).

    A series of degree 3 or less in one loop over the points, by Horner's rule from
    its leading coefficient ``c3`` (zero above the degree: a zero product adds
    nothing, so a quadratic gets the bits it would alone, and one loop compiles
    faster than one per degree); a longer one four coefficients a loop. ``c`` is
    indexed, not sliced: a view costs more than a short loop.
    """
    if length > 4:
        _long_series(W, k, c, length, sa, sb)
        return
    v, d = _VALS + k, _DERS + k
    c0, c1 = c[k, 0], _at(c, k, 1, length)
    c2, c3 = _at(c, k, 2, length), _at(c, k, 3, length)
    for j in range(W.shape[1]):
        s = sa * W[_Q, j] + sb
        p = c3 * s + c2
        dp = p + c3 * s
        p = p * s + c1
        dp = dp * s + p
        W[v, j] = p * s + c0
        W[d, j] = sa * dp


@nb.njit(cache=True, nogil=True, inline="always")
def _long_series(W, k, c, length, sa, sb):
    """:func:`_series` of degree 4 or more, four coefficients a loop over the points."""
    chunks = (length + 3) // 4
    for ch in range(chunks - 1, -1, -1):
        b = 4 * ch
        c0, c1 = c[k, b], _at(c, k, b + 1, length)
        c2, c3 = _at(c, k, b + 2, length), _at(c, k, b + 3, length)
        _horner4(W, k, sa, sb, c0, c1, c2, c3, ch == chunks - 1)


@nb.njit(cache=True, nogil=True, inline="always")
def _periodic(W, k, amplitude, wavenumber, phase, part):
    """Add ``amplitude sin(k q + phase)`` and its derivative to component ``k``.

    By the angle-sum rule about the anchor: ``sin(theta + x)`` with ``theta = k anchor
    + phase`` (rows ``_PER + 2 part`` and the next hold its sine and cosine) and
    ``x = k (q - anchor)`` small, whose sine and cosine are series; a point whose
    ``x`` exceeds :data:`MID_ANGLE` takes the library functions instead.
    """
    rs, rc, v, d = _PER + 2 * part, _PER + 2 * part + 1, _VALS + k, _DERS + k
    slope = amplitude * wavenumber
    far = False
    for j in range(W.shape[1]):
        x = wavenumber * (W[_Q, j] - W[_ANCHOR, j])
        far |= abs(x) > MID_ANGLE
        sx, cx = _sincos_mid(x)
        st, ct = W[rs, j], W[rc, j]
        value, derivative = W[v, j], W[d, j]
        W[_ACC, j], W[_ACCD, j] = value, derivative  # kept for a far point's sum
        W[v, j] = value + amplitude * (st * cx + ct * sx)
        W[d, j] = derivative + slope * (ct * cx - st * sx)
    if far:
        for j in range(W.shape[1]):
            if abs(wavenumber * (W[_Q, j] - W[_ANCHOR, j])) > MID_ANGLE:
                t = wavenumber * W[_Q, j] + phase
                W[v, j] = W[_ACC, j] + amplitude * np.sin(t)
                W[d, j] = W[_ACCD, j] + slope * np.cos(t)


@nb.njit(cache=True, nogil=True, inline="always")
def _periodic_guess(W, k, amplitude, wavenumber, part):
    """:func:`_periodic` by the angle-sum rule's first terms (``sin x`` to ``x^3``,
    ``cos x`` to ``x^2``): for :func:`_guess` only, whose error changes no result."""
    rs, rc, v, d = _PER + 2 * part, _PER + 2 * part + 1, _VALS + k, _DERS + k
    slope = amplitude * wavenumber
    for j in range(W.shape[1]):
        x = wavenumber * (W[_Q, j] - W[_ANCHOR, j])
        x2 = 0.5 * x * x
        sx, cx = x - (1.0 / 3.0) * x * x2, 1.0 - x2
        st, ct = W[rs, j], W[rc, j]
        value, derivative = W[v, j], W[d, j]
        W[v, j] = value + amplitude * (st * cx + ct * sx)
        W[d, j] = derivative + slope * (ct * cx - st * x)


@nb.njit(**_HELPER)
def _table(W, k, xp, fp):
    """Add the table ``xp, fp`` (linear between entries) and its slope to component ``k``."""
    for j in range(W.shape[1]):
        value, slope = _interp_slope(W[_Q, j], xp, fp)
        W[_VALS + k, j] += value
        W[_DERS + k, j] += slope


@nb.njit(cache=True, nogil=True, inline="always")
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


@nb.njit(cache=True, nogil=True, inline="always")
def _evaluate(W, i, rail, static, poly, other, full, guess):
    """Machine ``i``'s rail errors, their derivatives and the angles' sines and cosines at
    the rail positions ``W[_Q]``; ``static`` (6,) holds its errors constant along the rail
    and ``poly`` its merged series (:func:`_machine_series`).

    ``other[k]``: component ``k`` has a periodic part or a table (its series, if any,
    is the constant's row otherwise). Rows that do not change along the rail are
    written only if ``full`` (once per scratch).
    With ``guess``, periodic parts by :func:`_periodic_guess` and no angles' sines.
    """
    constant, degree = static, rail.poly_degree
    sa, sb = rail.s_scale, rail.s_offset
    for k in range(6):
        if degree[k] >= 0:
            _series(W, k, poly, degree[k] + 1, sa, sb)
        elif other[k] or full:
            _fill(W, _VALS + k, constant[k])
            _fill(W, _DERS + k, 0.0)
    kinds, components, coef = rail.kinds, rail.components, rail.coef
    for p in range(kinds.shape[0]):
        comp = components[p]
        if kinds[p] == 1:
            first = rail.coef_start[p]
            amplitude, phase = coef[first, i], coef[first + 1, i]
            if guess:
                _periodic_guess(W, comp, amplitude, rail.wavenumber[p], p)
            else:
                _periodic(W, comp, amplitude, rail.wavenumber[p], phase, p)
        elif kinds[p] == 2:
            first, length = rail.table_start[p], rail.table_len[p]
            xp, fp = rail.table_x[first : first + length], rail.table_y[first : first + length]
            _table(W, comp, xp, fp)
    for k in range(3):
        if guess:
            break
        if degree[3 + k] >= 0 or other[3 + k]:
            _angles(W, k)
        elif full:
            _fill(W, _SIN + k, np.sin(constant[3 + k]))
            _fill(W, _COS + k, np.cos(constant[3 + k]))


@nb.njit(cache=True, nogil=True, inline="always")
def _rail_vector(W, j, q, camera):
    """Point ``j``'s vector before ``A`` at rail position ``q`` and its derivative along the rail.

    Forward-mode differentiation of the rotations: rotating by an angle at rate ``a``
    adds ``a`` times the generator applied to the rotated vector.
    """
    s0, s1, s2 = W[_SIN, j], W[_SIN + 1, j], W[_SIN + 2, j]
    c0, c1, c2 = W[_COS, j], W[_COS + 1, j], W[_COS + 2, j]
    a0, a1, a2 = W[_DERS + 3, j], W[_DERS + 4, j], W[_DERS + 5, j]
    if camera is not None:  # the camera rides: (Rz Ry Rx)^T (w - delta - q x)
        x = W[_WX, j] - W[_VALS, j] - q
        y = W[_WY, j] - W[_VALS + 1, j]
        z = W[_WZ, j] - W[_VALS + 2, j]
        dx, dy, dz = -(W[_DERS, j] + 1.0), -W[_DERS + 1, j], -W[_DERS + 2, j]
        x, y = c2 * x + s2 * y, c2 * y - s2 * x
        dx, dy = c2 * dx + s2 * dy + a2 * y, c2 * dy - s2 * dx - a2 * x
        x, z = c1 * x - s1 * z, c1 * z + s1 * x
        dx, dz = c1 * dx - s1 * dz - a1 * z, c1 * dz + s1 * dx + a1 * x
        y, z = c0 * y + s0 * z, c0 * z - s0 * y
        dy, dz = c0 * dy + s0 * dz + a0 * z, c0 * dz - s0 * dy - a0 * y
        return x, y, z, dx, dy, dz
    x, y, z = W[_WX, j], W[_WY, j], W[_WZ, j]  # Rz Ry Rx w + delta + q x
    y, z = c0 * y - s0 * z, s0 * y + c0 * z
    dx, dy, dz = 0.0, -a0 * z, a0 * y
    x, z = c1 * x + s1 * z, c1 * z - s1 * x
    dx, dz = c1 * dx + s1 * dz + a1 * z, c1 * dz - s1 * dx - a1 * x
    x, y = c2 * x - s2 * y, s2 * x + c2 * y
    dx, dy = c2 * dx - s2 * dy - a2 * y, s2 * dx + c2 * dy + a2 * x
    x, y, z = x + W[_VALS, j] + q, y + W[_VALS + 1, j], z + W[_VALS + 2, j]
    return x, y, z, dx + W[_DERS, j] + 1.0, dy + W[_DERS + 1, j], dz + W[_DERS + 2, j]


@nb.njit(cache=True, nogil=True, inline="always")
def _guess(W, A, nominal, camera):
    """A first Newton step of every point's crossing, the rail's rotation taken to first
    order: ``R w = w + eps x w`` (a start for the exact passes of :func:`_newton`,
    which alone decide when a point is solved; this step's error only changes how
    many of them it takes). Rows ``_VALS`` and ``_DERS`` hold the profiles at ``W[_Q]``.
    Branch-free in which body rides (by factors of 0 and 1)."""
    inv_nominal = 1.0 / nominal
    a00, a01, a02, a03 = A[0, 0], A[0, 1], A[0, 2], A[0, 3]
    cs = 0.0 if camera is None else 1.0
    sign, object_rides = 1.0 - 2.0 * cs, 1.0 - cs
    for j in range(W.shape[1]):
        q = W[_Q, j]
        wx, wy, wz = W[_WX, j], W[_WY, j], W[_WZ, j]
        wx = wx - cs * q  # camera rides: a0 (w - delta - q x) - eps . ((w - q x) x a0)
        cx, cy, cz = wy * a02 - wz * a01, wz * a00 - wx * a02, wx * a01 - wy * a00
        e0, e1, e2 = W[_VALS + 3, j], W[_VALS + 4, j], W[_VALS + 5, j]
        r0, r1, r2 = W[_DERS + 3, j], W[_DERS + 4, j], W[_DERS + 5, j]
        f = (
            a00 * wx + a01 * wy + a02 * wz + a03
            + sign * (a00 * W[_VALS, j] + a01 * W[_VALS + 1, j] + a02 * W[_VALS + 2, j])
            + sign * (e0 * cx + e1 * cy + e2 * cz)
        ) + object_rides * a00 * q  # fmt: skip
        slope = sign * (
            a00 * (1.0 + W[_DERS, j]) + a01 * W[_DERS + 1, j] + a02 * W[_DERS + 2, j]
            + r0 * cx + r1 * cy + r2 * cz
        ) - cs * (e1 * a02 - e2 * a01)  # fmt: skip  # d/dq of (w - q x) x a0: (0, a02, -a01)
        exact = slope * inv_nominal > 0.25
        W[_Q, j] = q - f / (slope if exact else nominal)


@nb.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _newton(W, A, nominal, curvature, rho, sa, sb, camera, last):
    """One Newton step, with the exact derivative, of every unsolved point's crossing.

    Near the root a point's camera x is rounding noise of terms up to its ``size``
    (row ``_SIZE``): its tolerance is :data:`CONVERGED_ULPS` rounding units of that.
    It is solved when its step ``h`` is within the tolerance or, the derivative
    being exact and the point within the series' bounds (``|s| <= rho``), when
    ``(a size + b) h^2`` is below an eighth of it, ``(a, b) = curvature`` bounding
    |v''| (:func:`_machine_curvature`): the error left after the step is smaller.
    It then takes the step into its crossing and, to first order, into its camera y
    and z (rows ``_QF``, ``_YF``, ``_ZF``); later passes leave it alone. Branch-free,
    so that the loop vectorises (a fifth row stored, or a row read only in one arm of
    a selection, would stop that). Returns how many points are still to solve.
    """
    remaining = 0
    inv_nominal = 1.0 / nominal
    ulps = CONVERGED_ULPS * 2.220446049250313e-16
    tol_q, bound_a, bound_b = ulps / abs(nominal), 8.0 * curvature[0], 8.0 * curvature[1]
    # In locals: read from A inside the loop, they would be reloaded after every store.
    a00, a01, a02, a03 = A[0, 0], A[0, 1], A[0, 2], A[0, 3]
    a10, a11, a12, a13 = A[1, 0], A[1, 1], A[1, 2], A[1, 3]
    a20, a21, a22, a23 = A[2, 0], A[2, 1], A[2, 2], A[2, 3]
    for j in range(W.shape[1]):
        q = W[_Q, j]
        x, y, z, dx, dy, dz = _rail_vector(W, j, q, camera)
        f = a00 * x + a01 * y + a02 * z + a03
        slope = a00 * dx + a01 * dy + a02 * dz
        exact = slope * inv_nominal > 0.25  # else nearly flat or reversed: the nominal slope
        h = -f / (slope if exact else nominal)
        inside = abs(sa * q + sb) <= rho
        size = W[_SIZE, j]
        small = (bound_a * size + bound_b) * h * h <= ulps * size
        solved = (abs(h) <= tol_q * size) | (exact & inside & small)
        qf, yf, zf = W[_QF, j], W[_YF, j], W[_ZF, j]  # read here: kept, they vectorise
        active = np.isnan(qf)
        stop = active & (solved | last)
        go_on = active & ~stop
        x, y, z = x + h * dx, y + h * dy, z + h * dz
        W[_QF, j] = q + h if stop else qf
        W[_YF, j] = a10 * x + a11 * y + a12 * z + a13 if stop else yf
        W[_ZF, j] = a20 * x + a21 * y + a22 * z + a23 if stop else zf
        W[_Q, j] = q + h if go_on else q
        remaining += go_on
    return remaining


@nb.njit(**_HELPER)
def _newton_bracketed(W, A, nominal, curvature, rho, sa, sb, camera, last, first, bracket):
    """:func:`_newton` for the points still unsolved after :data:`FAST_PASSES`, safeguarded.

    There the profile has flattened camera x along the rail (or reversed it), and the
    nominal slope's step converges only by the factor ``1 - slope`` a pass. Each point
    keeps the rail positions where its camera x was last seen below and above zero
    (rows ``bracket`` and ``bracket + 1``, reset if ``first``), takes the step with the
    exact slope wherever that slope is positive (else the nominal one until both ends are
    known), and halves the bracket instead where the step would leave it, or the slope
    is not positive: a crossing between two evaluated positions is never lost,
    and the steps near it converge quadratically. The same tests decide when a point is
    solved. Rare, so written for clarity: this loop need not vectorise. Compiled on its
    own with plain roundings: with fused multiply-adds, LLVM's vectorised loop and its
    scalar remainder could fuse different products, so that a point's bits would depend on
    how many points share the call.
    """
    remaining = 0
    inv_nominal = 1.0 / nominal
    ulps = CONVERGED_ULPS * 2.220446049250313e-16
    tol_q, bound_a, bound_b = ulps / abs(nominal), 8.0 * curvature[0], 8.0 * curvature[1]
    lo_row, hi_row = bracket, bracket + 1
    for j in range(W.shape[1]):
        if first:
            W[lo_row, j], W[hi_row, j] = -np.inf, np.inf
        if W[_QF, j] == W[_QF, j]:  # solved (not NaN); np.isnan would cost compilation
            continue
        q = W[_Q, j]
        x, y, z, dx, dy, dz = _rail_vector(W, j, q, camera)
        f = A[0, 0] * x + A[0, 1] * y + A[0, 2] * z + A[0, 3]
        slope = A[0, 0] * dx + A[0, 1] * dy + A[0, 2] * dz
        if f * inv_nominal < 0.0:  # camera x rises with q nominally: the crossing is above
            W[lo_row, j] = max(W[lo_row, j], q)
        elif f * inv_nominal > 0.0:
            W[hi_row, j] = min(W[hi_row, j], q)
        rising = slope * inv_nominal > 0.0
        h = -f / (slope if rising else nominal)
        exact = slope * inv_nominal > 0.25
        size = W[_SIZE, j]
        small = (bound_a * size + bound_b) * h * h <= ulps * size
        inside = abs(sa * q + sb) <= rho
        if (abs(h) <= tol_q * size) or (exact and inside and small) or f == 0.0 or last:
            x, y, z = x + h * dx, y + h * dy, z + h * dz
            W[_QF, j] = q + h
            W[_YF, j] = A[1, 0] * x + A[1, 1] * y + A[1, 2] * z + A[1, 3]
            W[_ZF, j] = A[2, 0] * x + A[2, 1] * y + A[2, 2] * z + A[2, 3]
            continue
        lo, hi = W[lo_row, j], W[hi_row, j]
        step = q + h  # a rising step stays on the crossing's side of q, so within an open end
        # A step onto an end already evaluated would repeat it: Newton's 2-cycles end here.
        if lo > -np.inf and hi < np.inf and not (rising and lo < step < hi):
            step = 0.5 * (lo + hi)
        W[_Q, j] = step
        remaining += 1
    return remaining


@nb.njit(cache=True, nogil=True, inline="always")
def _series_length(rail):
    """Coefficients of the longest merged series, at least one (``D + 1``)."""
    length = 1
    for k in range(6):
        length = max(length, rail.poly_degree[k] + 1)
    return length


@nb.njit(cache=True, nogil=True, inline="always")
def _static(rail, i, e, joint, static):
    """Machine ``i``'s rail errors constant along the travel into ``static`` (6,): its
    profiles' constants plus the rail joint's entries of its error vector ``e``."""
    for k in range(6):
        static[k] = rail.constant[i, k] + e[6 * joint + k]


@nb.njit(cache=True, nogil=True, inline="always")
def _machine_series(rail, i, static, poly):
    """Machine ``i``'s power series in ``s`` per component into ``poly`` (6, D + 1),
    constant first: its series parts summed in order, the component's constant
    (``static``, see :func:`_static`) added.
    The kernel evaluates these, not the parts one by one."""
    for k in range(6):
        for d in range(poly.shape[1]):
            poly[k, d] = 0.0
    for p in range(rail.kinds.shape[0]):
        if rail.kinds[p] == 0:
            k, first = rail.components[p], rail.coef_start[p]
            for d in range(rail.coef_len[p]):
                poly[k, d] += rail.coef[first + d, i]
    for k in range(6):
        if rail.poly_degree[k] >= 0:
            poly[k, 0] += static[k]


@nb.njit(cache=True, nogil=True, inline="always")
def _machine_curvature(rail, i, static, poly):
    """``a, b`` (1/mm^2, 1/mm) with ``a size + b >= |v''|`` for machine ``i``, ``v`` a
    point's camera-side vector, from its merged series ``poly`` (:func:`_machine_series`).

    ``v`` is ``R(eps) w + delta + q x`` (object rides) or ``R(eps)^T (w - delta - q x)``
    (camera rides). With ``R`` a product of rotations, ``|(R w)''| <= |w| (sum |eps''|
    + (sum |eps'|)^2)``, and the rest adds ``2 sum |eps'| (sum |delta'| + 1) + sum
    |delta''|``; ``size`` bounds ``|w| + |q|`` and ``sum |delta|`` is added to it.
    Each sum is of per-part bounds over ``|s| <= SERIES_BOUND + S_MARGIN``: a series'
    from its absolute coefficients, a sine's from its amplitude; a table's slope jumps,
    so any table makes the bound infinite.
    """
    sa, rho = rail.s_scale, SERIES_BOUND + S_MARGIN
    d0, d1, d2, e1, e2 = 0.0, 0.0, 0.0, 0.0, 0.0
    for k in range(6):
        m0, m1, m2 = abs(static[k]), 0.0, 0.0
        if rail.poly_degree[k] >= 0:
            m0 = 0.0
            r0, r1, r2 = 1.0, 0.0, 0.0  # rho^d and the derivatives' factors d rho^(d-1) sa, ...
            for d in range(rail.poly_degree[k] + 1):
                c = abs(poly[k, d])
                m0 += c * r0
                m1 += c * r1
                m2 += c * r2
                r2 = (d + 1) * sa * r1
                r1 = (d + 1) * sa * r0
                r0 *= rho
        if k < 3:
            d0, d1, d2 = d0 + m0, d1 + m1, d2 + m2
        else:
            e1, e2 = e1 + m1, e2 + m2
    for p in range(rail.kinds.shape[0]):
        if rail.kinds[p] == 2:
            return np.inf, np.inf
        if rail.kinds[p] == 1:
            a, k = abs(rail.coef[rail.coef_start[p], i]), rail.wavenumber[p]
            if rail.components[p] < 3:
                d0, d1, d2 = d0 + a, d1 + a * k, d2 + a * k * k
            else:
                e1, e2 = e1 + a * k, e2 + a * k * k
    a = e2 + e1 * e1
    return a, d0 * a + 2.0 * e1 * (d1 + 1.0) + d2


@nb.njit(cache=True, fastmath=False, error_model="numpy")
def series_and_curvature(rail):
    """Every machine's merged series (n, 6, D + 1) and curvature bound (n, 2) as the
    profile kernel computes them, machine by machine (:func:`_machine_series`,
    :func:`_machine_curvature`): for tests and inspection. From ``rail.constant`` alone:
    the kernel adds the rail joint's entries of each error vector to it (:func:`_static`),
    so to match a kernel run pack the rail with them, ``packed(extra=errors[:, cols])``."""
    n = rail.constant.shape[0]
    poly = np.empty((n, 6, _series_length(rail)))
    curvature = np.empty((n, 2))
    for i in range(n):
        static = rail.constant[i]
        _machine_series(rail, i, static, poly[i])
        curvature[i, 0], curvature[i, 1] = _machine_curvature(rail, i, static, poly[i])
    return poly, curvature


@nb.njit(**{**_HELPER, "fastmath": {"contract"}})
def _profile_machine(
    i, e, chain, img, rail, anchor, trig, other, rho, passes, W, static, poly, w8, ox, oy,
    bracketed, camera,
):  # fmt: skip
    """Image errors ``ox``, ``oy`` (m,) of machine ``i`` with rail errors along the travel.

    Each point's crossing by Newton's method with the exact derivative, from its
    crossing without the rail's errors, all points at once, step by step (two on
    the paper's rail). A periodic part is summed about the point's anchor, its
    crossing on the error-free machine. A
    point stops when solved (:func:`_newton`) or after ``passes`` steps; its
    numbers depend on nothing but itself. ``trig`` (2 P, m) holds the sines and
    cosines of the periodic parts' ``k anchor``, ``other`` (6,) flags the components
    with a periodic part or a table, ``|s| <= rho`` is where the curvature bound
    holds; ``W`` (``_PER + 2 P``, m), ``static`` (6,), ``poly`` (6, D + 1) and ``w8``
    (8, 3, 4) are scratch.

    ``fastmath={"contract"}`` lets a product and a sum fuse into one rounding (FMA)
    in the helpers inlined here; the table lookup and the chain, compiled on their
    own, keep plain roundings (the chain's are the closed form's).
    """
    px, py, m, P = img.px, img.py, img.px.shape[0], rail.kinds.shape[0]
    _split(e, chain.offsets, chain.n_object, chain.rail, w8, False)
    A, B = w8[6], w8[7]
    nominal = A[0, 0] if camera is None else -A[0, 0]
    for p in range(P):
        if rail.kinds[p] == 1:  # sin and cos of k anchor + phase, by the angle-sum rule
            phase = rail.coef[rail.coef_start[p] + 1, i]
            sp, cp = np.sin(phase), np.cos(phase)
            for j in range(m):
                W[_PER + 2 * p, j] = trig[2 * p, j] * cp + trig[2 * p + 1, j] * sp
                W[_PER + 2 * p + 1, j] = trig[2 * p + 1, j] * cp - trig[2 * p, j] * sp
    _static(rail, i, e, chain.rail, static)
    _machine_series(rail, i, static, poly)
    curvature = _machine_curvature(rail, i, static, poly)
    b00, b01, b03, b10, b11, b13 = B[0, 0], B[0, 1], B[0, 3], B[1, 0], B[1, 1], B[1, 3]
    b20, b21, b23 = B[2, 0], B[2, 1], B[2, 3]
    a00, a01, a02, a03 = A[0, 0], A[0, 1], A[0, 2], A[0, 3]
    inv_nominal = 1.0 / nominal
    for j in range(m):  # two loops of few stores each vectorise
        W[_WX, j] = b00 * px[j] + b01 * py[j] + b03
        W[_WY, j] = b10 * px[j] + b11 * py[j] + b13
        W[_WZ, j] = b20 * px[j] + b21 * py[j] + b23
    for j in range(m):
        x, y, z = W[_WX, j], W[_WY, j], W[_WZ, j]
        q = -(a00 * x + a01 * y + a02 * z + a03) * inv_nominal  # the crossing without the rail
        W[_Q, j], W[_QF, j] = q, np.nan
        W[_SIZE, j] = abs(x) + abs(y) + abs(z) + abs(q) + abs(a03)
    sa, sb = rail.s_scale, rail.s_offset
    left = 0
    for it in range(-1, passes):  # pass -1: the first-order step (one _evaluate compiled)
        _evaluate(W, i, rail, static, poly, other, it <= 0, it < 0)
        last = it == passes - 1
        if it < 0:
            _guess(W, A, nominal, camera)
            continue
        if bracketed is None:  # pruned at compile time: no bracketed passes compiled in
            left = _newton(W, A, nominal, curvature, rho, sa, sb, camera, False)
        elif it < FAST_PASSES:
            left = _newton(W, A, nominal, curvature, rho, sa, sb, camera, last)
        else:
            first, bracket = it == FAST_PASSES, _PER + 2 * P
            left = _newton_bracketed(
                W, A, nominal, curvature, rho, sa, sb, camera, last, first, bracket
            )
        if left == 0:
            break
    f, k1, d, x0 = img.focal_length_mm, img.k1, img.d_nominal, img.x_origin
    x_ideal, y_ideal = img.x_ideal, img.y_ideal
    for j in range(m):
        u = W[_YF, j] / (W[_ZF, j] + f)
        ox[j] = -W[_QF, j] * d - x0 - x_ideal[j]
        oy[j] = f * u * (1.0 + k1 * u * u) - y_ideal[j]
    return left


@nb.njit(cache=True, nogil=True, error_model="numpy")
def profile_image_error(
    errors, chain, img, rail, passes, start, stop, out_x, out_y, unsolved, bracketed=None,
    camera=None,
):  # fmt: skip
    """Exact image error of machines ``start ... stop - 1`` with rail errors along the travel.

    The crossing by Newton's method with the exact derivative of the rail's errors
    (:func:`_profile_machine`); each point stops once solved, so its numbers are
    the same whatever the batch or the other points. Serial and free of the GIL:
    callers run ranges of machines in threads (a ``parallel=True`` loop would add
    seconds of compilation). The per-pass helpers are inlined into the machine's
    function: a call that passes the rail's bundle costs more than a short loop.

    Parameters
    ----------
    errors : (n, 6 J)
        Error vectors, mm and rad. The rail's six entries, constant along the travel,
        are added to ``rail.constant``.
    chain : ChainFrames
    img : Imaging
        See :func:`image_error`.
    rail : PackedRail
        The rail's errors, constant and varying (:meth:`RailProfiles.packed`).
    passes : int
        Most Newton steps per point.
    start, stop : int
        The machines (rows of ``errors``) to compute.
    out_x, out_y : (n, m)
        Receive ``err_x`` (object mm) and ``err_y`` (image-plane mm) in those rows.
    unsolved : (n,) bool
        Set where a machine has points unsolved after its passes (their errors NaN).
    bracketed : None or True
        None: the vectorised passes only (give ``passes`` = :data:`FAST_PASSES`),
        points still unsolved left NaN and flagged in ``unsolved``. True: only the
        flagged machines of the range, again, their points going on by bracketed passes
        (:func:`_newton_bracketed`) after the same first ones: the same bits as one run
        would give. A second compilation of the machine's function, made only when a
        study first needs it, so that a first run compiles no bracketed passes.
    camera : None or True
        None: the object rides the rail; True: the camera does (``chain.rail >=
        chain.n_object``). A type rather than a flag, like ``bracketed``: each
        geometry compiles its own machine's function, with only its own rotations.
    """
    m, P = img.px.shape[0], rail.kinds.shape[0]
    other = np.zeros(6, dtype=np.bool_)
    for p in range(P):
        if rail.kinds[p] != 0:
            other[rail.components[p]] = True
    rho = SERIES_BOUND  # the same for every point: its numbers depend on it alone
    # Each point's profile-free crossing anchors the periodic parts' phases.
    anchor = np.empty(m)
    for j in range(m):
        anchor[j] = -(img.x_ideal[j] + img.x_origin) / img.d_nominal
    trig = np.empty((2 * P, m))
    for p in range(P):
        for j in range(m):
            trig[2 * p, j] = np.sin(rail.wavenumber[p] * anchor[j])
            trig[2 * p + 1, j] = np.cos(rail.wavenumber[p] * anchor[j])
    W = np.empty((_PER + 2 * P + 2, m))  # the last two rows: the bracketed passes' bounds
    static, poly = np.empty(6), np.empty((6, _series_length(rail)))
    w8 = np.empty((8, 3, 4))
    for j in range(m):
        W[_ANCHOR, j] = anchor[j]  # no machine writes this row
    for i in range(start, stop):
        if bracketed is not None and not unsolved[i]:
            continue
        unsolved[i] = 0 < _profile_machine(
            i,
            errors[i],
            chain,
            img,
            rail,
            anchor,
            trig,
            other,
            rho,
            passes,
            W,
            static,
            poly,
            w8,
            out_x[i],
            out_y[i],
            bracketed,
            camera,
        )
