"""The allocation's bisection on the surrogate scale, traced by hand with a stand-in
verification: which scales it tries and where it stops, at the edges of its tests.

The traces pick dyadic scales whose bracket is exactly 2 % wide, the tolerance at
which the search is still to go on (it stops only below 2 %).
"""

from __future__ import annotations

import numpy as np
import pytest

from tolalloc.analysis.allocation import BISECTION, _bisect
from tolalloc.analysis.verification import Trial
from tolalloc.errors import InfeasibleBudget


class _Scripted:
    """Passes at the scales in ``passes``, is infeasible at those in ``infeasible``,
    fails at every other scale; records the scales tried."""

    def __init__(self, passes=(), infeasible=()):
        self.passes, self.infeasible, self.tried = set(passes), set(infeasible), []

    def __call__(self, scale):
        self.tried.append(scale)
        if scale in self.infeasible:
            raise InfeasibleBudget(f"infeasible at {scale}")
        return Trial(np.array([scale]), None, None, scale in self.passes)


def test_a_bracket_exactly_two_percent_wide_is_bisected_once_more():
    """By hand: 1 fails, 0.5 and 0.75 pass, 0.875, 0.8125 and 0.78125 fail, 0.765625
    passes: [0.765625, 0.78125] is 0.015625 / 0.78125 = 2 % wide, not below 2 %, so
    0.7734375 is tried; it passes and the bracket (1 %) closes there."""
    assert BISECTION["rtol"] == 0.02 and (0.78125 - 0.765625) / 0.78125 == 0.02
    fake = _Scripted(passes={0.5, 0.75, 0.765625, 0.7734375})
    scale, trial = _bisect(fake, (1.0, 1.0), 0.99)
    assert fake.tried == [1.0, 0.5, 0.75, 0.875, 0.8125, 0.78125, 0.765625, 0.7734375]
    assert scale == 0.7734375 and trial.passed and trial.bands[0] == scale


def test_a_failure_exactly_two_percent_above_an_infeasible_floor_is_bisected_once_more():
    """By hand: 1 fails, 0.5 and 0.75 are infeasible, 0.875, 0.8125 and 0.78125 fail,
    0.765625 is infeasible: fail and floor are exactly 2 % apart, so 0.7734375 is
    tried (it fails) and only then (1 % apart) the search gives up."""
    fake = _Scripted(infeasible={0.5, 0.75, 0.765625})
    with pytest.raises(InfeasibleBudget) as err:
        _bisect(fake, (1.0, 2.0), 0.99)
    assert fake.tried == [1.0, 0.5, 0.75, 0.875, 0.8125, 0.78125, 0.765625, 0.7734375]
    assert "below target down to 0.773438 of the first-order budget" in str(err.value)
    assert "and 0.765625 of it is infeasible." in str(err.value)


def test_a_search_that_never_meets_an_infeasible_scale_says_nothing_of_one():
    """By hand: every scale fails and none is infeasible: it halves 16 times
    (8 halvings + 8 steps) from 1 to 2^-15 and the message ends at the floor (0),
    with no infeasible trial's explanation after it."""
    fake = _Scripted()
    with pytest.raises(InfeasibleBudget) as err:
        _bisect(fake, (0.5, 0.25), 0.9)
    assert fake.tried == [0.5**i for i in range(16)]
    message = str(err.value)
    assert message.startswith("no allocation within the bounds meets (0.5, 0.25) px at 90.00 %")
    assert message.endswith(
        "the Monte Carlo yield stays below target down to 3.05176e-05 of the first-order "
        "budget, and 0 of it is infeasible."
    )
