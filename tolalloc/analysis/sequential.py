"""Sequential verification: stop a Monte Carlo run as soon as its verdict is sure.

The procedure is the beta-binomial mixture confidence sequence for a Bernoulli
rate (Robbins 1970; Howard, Ramdas, McAuliffe & Sekhon 2021, *Ann. Statist.*
49, sec. 3.4). With ``F`` failures (machines out of budget) among ``n``, and a
Beta(a, b) mixing density, the statistic

    M_n(q) = B(a + F, b + n - F) / B(a, b) / (q^F (1 - q)^(n - F))

is a nonnegative martingale with mean 1 under a true failure rate ``q``, so by
Ville's inequality ``P(M_n(q) >= 1 / alpha for some n) <= alpha``. The set
``{q : M_n(q) < 1 / alpha}`` is an interval that covers the true rate at every
``n`` at once with probability at least ``1 - alpha``: the run may look at it
after every block and stop whenever it likes without inflating the error.

A run looks only at block ends, in block order, so where it stops depends on
the seed alone, never on the schedule. It passes once the interval's upper end
is below the allowed failure rate ``1 - target`` and fails once its lower end
is above it; at ``max_samples`` it stops undecided ("unverified"). The chance
of passing a design whose true yield is below target is at most ``alpha``
(and likewise of failing one above target).

The mixing density is centred on the allowed rate, ``a = 1``,
``b = a (1 - q*) / q*``: one expected failure's worth of prior weight, which
makes the sequence tightest near the decision boundary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq
from scipy.special import betaln, xlog1py, xlogy

from tolalloc.errors import ParameterError

PASS, FAIL, UNDECIDED = "pass", "fail", "undecided"


def _log_martingale(q, failures, n, a, b):
    return (
        betaln(a + failures, b + n - failures)
        - betaln(a, b)
        - xlogy(failures, q)
        - xlog1py(n - failures, -q)
    )


def confidence_sequence(failures: int, n: int, alpha: float, allowed_rate: float):
    """The anytime-valid interval for the failure rate after ``n`` machines.

    Parameters
    ----------
    failures : int
        Machines out of budget so far.
    n : int
        Machines run so far (``n >= 1``).
    alpha : float
        Error rate over the whole run, ``0 < alpha < 1``.
    allowed_rate : float
        ``1 - target yield``: centres the mixing density.

    Returns
    -------
    (float, float)
        Lower and upper end of the failure rate's interval.
    """
    a = 1.0
    b = a * (1.0 - allowed_rate) / allowed_rate
    level = np.log(1.0 / alpha)
    mle = failures / n

    def excess(q):
        return _log_martingale(q, failures, n, a, b) - level

    tiny = 1e-300
    lower = 0.0 if failures == 0 or excess(tiny) < 0 else brentq(excess, tiny, mle)
    upper = 1.0 if excess(1.0 - 1e-16) < 0 else brentq(excess, max(mle, tiny), 1.0 - 1e-16)
    if failures == 0:
        lower = 0.0
    return lower, upper


@dataclass(frozen=True)
class SequentialVerdict:
    """Where a sequential verification stopped.

    Attributes
    ----------
    decision : str
        ``"pass"``, ``"fail"`` or ``"undecided"`` (reached ``max_samples``).
    samples : int
        Machines run when it stopped.
    failures : int
        Machines out of budget among them.
    yield_interval : (float, float)
        The anytime-valid interval for the yield, ``1 -`` the failure rate's.
    """

    decision: str
    samples: int
    failures: int
    yield_interval: tuple[float, float]


class SequentialTest:
    """Decide ``yield >= target`` from a stream of blocks, looking after each block.

    Parameters
    ----------
    target : float
        The yield to verify, ``0 < target < 1``.
    alpha : float
        Error rate: the chance of a wrong verdict over the whole run.
    max_samples : int
        Stop undecided once this many machines have been run.
    """

    def __init__(self, target: float, alpha: float = 0.05, max_samples: int = 1_000_000):
        if not 0.0 < target < 1.0:
            raise ParameterError("target", f"expected a yield in (0, 1), got {target!r}")
        if not 0.0 < alpha < 1.0:
            raise ParameterError("alpha", f"expected an error rate in (0, 1), got {alpha!r}")
        if int(max_samples) != max_samples or max_samples < 1:
            raise ParameterError("max_samples", f"expected a positive int, got {max_samples!r}")
        self.target, self.alpha, self.max_samples = target, alpha, int(max_samples)
        self.n = self.failures = 0

    def update(self, n: int, failures: int) -> SequentialVerdict:
        """Add one block (``n`` machines, ``failures`` out of budget) and look."""
        self.n += int(n)
        self.failures += int(failures)
        decision = decide(self.failures, self.n, self.target, self.alpha)[()]
        if decision is None and self.n >= self.max_samples:
            decision = UNDECIDED
        if decision is None:
            return SequentialVerdict(None, self.n, self.failures, (np.nan, np.nan))
        lo, hi = confidence_sequence(self.failures, self.n, self.alpha, 1.0 - self.target)
        return SequentialVerdict(decision, self.n, self.failures, (1.0 - hi, 1.0 - lo))


def decide(failures, n, target: float, alpha: float):
    """The verdict after ``n`` machines with ``failures`` out of budget, vectorised.

    The allowed rate ``q* = 1 - target`` has left the interval exactly when
    ``M_n(q*) >= 1 / alpha``; which side it left on is the side of ``F / n``.

    Parameters
    ----------
    failures, n : array_like of int
        Broadcast together.
    target, alpha : float

    Returns
    -------
    ndarray of object
        ``"pass"``, ``"fail"`` or ``None`` (look again) per element.
    """
    failures, n = np.broadcast_arrays(np.asarray(failures, float), np.asarray(n, float))
    allowed = 1.0 - target
    a, b = 1.0, (1.0 - allowed) / allowed
    out = _log_martingale(allowed, failures, n, a, b) >= np.log(1.0 / alpha)
    verdict = np.full(failures.shape, None, dtype=object)
    verdict[out & (failures < allowed * n)] = PASS
    verdict[out & (failures > allowed * n)] = FAIL
    return verdict


def samples_needed(target: float, alpha: float = 0.05) -> int:
    """Machines a flawless design needs before it can pass: the first ``n`` with no
    failure at which the interval's upper end drops below ``1 - target``."""
    allowed = 1.0 - target
    a, b = 1.0, (1.0 - allowed) / allowed
    level = np.log(1.0 / alpha)

    def excess(n):
        return _log_martingale(allowed, 0, n, a, b) - level

    hi = 1.0 / allowed
    while excess(hi) < 0:
        hi *= 2.0
    return int(np.ceil(brentq(excess, 1.0, hi)))
