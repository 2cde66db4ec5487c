"""The one-pass fold checked against numbers worked out by hand and against numpy's
sequential sums (cumsum), including the cases a pass over memory can get wrong: a
NaN first, inside or last along a machine's points, an infinite error, rows that
are all negative or all below one pixel, and input that is not float. Written to
kill the mutants of analysis/folding.py (its numba kernel run as Python with
NUMBA_DISABLE_JIT=1 for mutmut, which skips decorated functions otherwise)."""

from __future__ import annotations

import numpy as np
import pytest

from tolalloc.analysis.folding import fold


def test_fold_of_a_small_block_by_hand():
    # direction 0: machines (1, -3) and (-0.25, 0.5); direction 1: (2, 2) and (-4, 0)
    err = np.array([[[1.0, -3.0], [-0.25, 0.5]], [[2.0, 2.0], [-4.0, 0.0]]])
    worst, mean, m2 = fold(err)
    np.testing.assert_array_equal(worst, [[3.0, 0.5], [2.0, 4.0]])
    # per point j, direction d: mean over the two machines, sum of squared deviations
    np.testing.assert_array_equal(mean, [[0.375, -1.0], [-1.25, 1.0]])
    np.testing.assert_array_equal(m2, [[0.78125, 18.0], [6.125, 2.0]])


def test_fold_of_small_negative_errors_is_their_largest_magnitude():
    err = -np.array([[[0.01, 0.3, 0.2]], [[0.4, 0.0, 0.1]]])  # all |e| < 1, all <= 0
    worst, mean, m2 = fold(err)
    np.testing.assert_array_equal(worst, [[0.3], [0.4]])
    np.testing.assert_array_equal(mean, err[:, 0, :].T)  # one machine: its own values
    np.testing.assert_array_equal(m2, np.zeros((3, 2)))


@pytest.mark.parametrize("where", [0, 3, 6])
def test_a_nan_anywhere_along_a_machine_flags_only_that_machine(where):
    rng = np.random.default_rng(where)
    err = rng.normal(size=(2, 5, 7))
    err[0, 2, where] = np.nan
    worst, mean, m2 = fold(err)
    assert np.isnan(worst[0, 2])
    keep = np.ones(5, bool)
    keep[2] = False
    np.testing.assert_array_equal(worst[0, keep], np.abs(err[0, keep]).max(axis=1))
    np.testing.assert_array_equal(worst[1], np.abs(err[1]).max(axis=1))
    assert np.isnan(mean[where, 0]) and np.isnan(m2[where, 0])
    others = np.delete(np.arange(7), where)
    assert np.isfinite(mean[others]).all() and np.isfinite(m2[others]).all()


def test_an_infinite_error_is_the_worst():
    err = np.zeros((2, 3, 4))
    err[1, 0, 2] = -np.inf
    with np.errstate(invalid="ignore"):  # inf - inf in m2, when run as Python
        worst, mean, _ = fold(err)
    assert worst[1, 0] == np.inf and not worst[0].any() and not worst[1, 1:].any()
    assert mean[2, 1] == -np.inf


def test_integer_input_folds_as_its_float_values():
    rng = np.random.default_rng(9)
    err = rng.integers(-50, 50, size=(2, 40, 6))
    worst, mean, m2 = fold(err)
    f = err.astype(float)
    np.testing.assert_array_equal(worst, np.abs(f).max(axis=2))
    want_mean = np.cumsum(f, axis=1)[:, -1] / 40
    np.testing.assert_array_equal(mean, want_mean.T)
    np.testing.assert_array_equal(m2, np.cumsum((f - want_mean[:, None, :]) ** 2, axis=1)[:, -1].T)
    assert worst.dtype == mean.dtype == m2.dtype == np.float64
