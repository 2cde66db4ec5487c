"""Matrix products over a batch of machines that give each machine the same bits
whatever the batch."""

from __future__ import annotations

import numpy as np


def by_rows(X, B) -> np.ndarray:
    """``X @ B`` for machines in the rows of ``X`` (n, k); ``B`` is (k, r).

    Each row's result has the same bits whatever ``n``. BLAS chooses its routine
    and its blocking by the shape (one row by gemv, few rows by other kernels than
    many), and its sums run in another order in each: a machine got other bits
    alone in its block (the last block of a run, or a block ``evaluate`` sized to
    its memory) than in a larger one. numpy's einsum without optimisation sums
    each element's products in one loop, the same for every row (measured 1.2x to
    3x the time of BLAS on these shapes), given C-ordered operands: its order of
    summation follows their layout, and a reshaped view is Fortran-ordered in a
    block of many machines but not in a block of one.
    """
    return np.einsum("nk,kr->nr", np.ascontiguousarray(X), np.ascontiguousarray(B))
