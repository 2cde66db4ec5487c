"""A block's errors folded into its statistics, and a calibrated block's correction
taken off its errors.

The fold is numpy's, with one temporary of the block's size instead of three (the
maxima without absolute values, the squares in place). A numba fold in one pass
was faster by about 2 ms a block but added half a second to the first run's
compilation, whose target it then missed. Every sum runs machine after machine
for every point, so the numbers are the bits
:meth:`tolalloc.analysis.streaming.Moments.of` gave for runs of more than one
point, and a run of one point now has them too.
"""

from __future__ import annotations

import numba as nb
import numpy as np


def _sums(values: np.ndarray) -> np.ndarray:
    """Sums over axis 1 of ``(D, n, b)``, machine after machine.

    numpy reduces a non-contiguous axis in order but a contiguous one pairwise: with
    one point (``b = 1``, the last run of an uneven split) the machines' axis is the
    contiguous one, so that run is summed by ``cumsum``, which is sequential.
    """
    if values.shape[2] > 1:
        return values.sum(axis=1)
    return np.cumsum(values, axis=1)[:, -1]


def fold(err: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Worst |error| per machine and per-point moments of a block.

    Parameters
    ----------
    err : ndarray, shape (D, n, m)
        Errors per direction, machine and point (pixels).

    Returns
    -------
    worst : ndarray, shape (D, n)
        Each machine's largest |error| over the points, per direction (NaN if any is).
    mean, m2 : ndarray, shape (m, D)
        Per point and direction: the mean over the machines, and the sum of
        squared deviations from it.
    """
    err = np.asarray(err, dtype=float)
    n = err.shape[1]
    worst = np.maximum(err.max(axis=2), -err.min(axis=2))  # |error|, no temporary
    mean = _sums(err) / n
    dev = err - mean[:, None, :]
    np.square(dev, out=dev)
    return worst, mean.T, _sums(dev).T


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
