"""A block's errors folded into its statistics, and a calibrated block's correction
taken off its errors, each in one pass over memory.

numpy would make five passes over the (2, n, m) errors (their absolute values,
the maxima, the means, the deviations and their squares), each a temporary of
the block's size: on the paper study that took about as long as a third of
the model. The sums run in the order numpy's reductions take (machine by
machine for every point), so the numbers are the same bits as
:meth:`tolalloc.analysis.streaming.Moments.of`.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _fold(err, worst, mean, m2):
    D, n, m = err.shape
    for d in range(D):
        for j in range(m):
            mean[j, d] = 0.0
            m2[j, d] = 0.0
        for i in range(n):
            w = 0.0
            bad = False
            for j in range(m):
                v = err[d, i, j]
                mean[j, d] += v
                a = abs(v)
                bad |= np.isnan(v)
                w = a if a > w else w
            worst[d, i] = np.nan if bad else w
        for j in range(m):
            mean[j, d] /= n
        for i in range(n):
            for j in range(m):
                dev = err[d, i, j] - mean[j, d]
                m2[j, d] += dev * dev


def fold(err: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Worst |error| per machine and per-point moments of a block.

    Parameters
    ----------
    err : ndarray, shape (D, n, m)
        Errors per direction, machine and point (pixels); C-contiguous.

    Returns
    -------
    worst : ndarray, shape (D, n)
        Each machine's largest |error| over the points, per direction (NaN if any is).
    mean, m2 : ndarray, shape (m, D)
        Per point and direction: the mean over the machines, and the sum of
        squared deviations from it.
    """
    err = np.ascontiguousarray(err, dtype=float)
    D, n, m = err.shape
    worst, mean, m2 = np.empty((D, n)), np.empty((m, D)), np.empty((m, D))
    _fold(err, worst, mean, m2)
    return worst, mean, m2


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _subtract(e, theta, apply):
    D, n, b = e.shape
    for d in range(D):
        for i in range(n):
            for k in range(theta.shape[1]):
                t = theta[i, k]
                for j in range(b):
                    e[d, i, j] -= t * apply[d, j, k]


def subtract_correction(e: np.ndarray, theta: np.ndarray, apply: np.ndarray) -> np.ndarray:
    """``e -= sum_k theta[:, k] apply[:, :, k]``, in place, parameter after parameter.

    Each machine's calibrated correction taken off its errors in one pass, with the
    numbers of numpy's ``e -= theta[None, :, k, None] * apply[:, None, :, k]`` for
    ``k = 0, 1, ...`` (each product rounded, then subtracted, in that order), which
    made a temporary of the block's size per parameter.

    Parameters
    ----------
    e : ndarray, shape (D, n, b)
        Errors per direction, machine and point, C-contiguous, changed in place.
    theta : ndarray, shape (n, p)
        Each machine's fitted parameters.
    apply : ndarray, shape (D, b, p)
        Each parameter's effect at each point.

    Returns
    -------
    ndarray
        ``e``.
    """
    if not e.flags.c_contiguous or e.dtype != np.float64:
        raise ValueError("e must be a C-contiguous float64 array")  # it is changed in place
    _subtract(e, np.ascontiguousarray(theta, dtype=float), np.ascontiguousarray(apply, dtype=float))
    return e
