"""Drawing steps and preferred numbers: the values a band may take on a drawing.

A band is dimensioned to a step (1 um, 0.01 arcsec) or to an ISO 3
preferred-number series. Binary floats cannot hold most decimal steps, so a
value computed on a step is rounded to the step's decimals before it is shown
or written (``12.03``, not ``12.030000000000001``).
"""

from __future__ import annotations

from decimal import Decimal

SERIES = {  # ISO 3 preferred numbers, one decade
    "R5": (1.0, 1.6, 2.5, 4.0, 6.3),
    "R10": (1.0, 1.25, 1.6, 2.0, 2.5, 3.15, 4.0, 5.0, 6.3, 8.0),
    "R20": (
        1.0,
        1.12,
        1.25,
        1.4,
        1.6,
        1.8,
        2.0,
        2.24,
        2.5,
        2.8,
        3.15,
        3.55,
        4.0,
        4.5,
        5.0,
        5.6,
        6.3,
        7.1,
        8.0,
        9.0,
    ),
}


def decimals(value: float) -> int:
    """Decimal places of the shortest text that reads back as ``value``.

    ``decimals(0.01) == 2``, ``decimals(2.5) == 1``, ``decimals(10.0) == 0``,
    ``decimals(1e-05) == 5``.
    """
    exponent = Decimal(repr(float(value))).normalize().as_tuple().exponent
    return max(0, -int(exponent))
