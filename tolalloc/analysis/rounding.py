"""Rounding allocated half-widths to what a drawing states: a multiple of the
drawing step of the band's kind, or a value of a preferred-number series.

Rounding is down (a tighter band never breaks the surrogate's budget) and the
result carries the step's decimals, so that it is shown and written as drawn
(``12.03``, not ``12.030000000000001``).
"""

from __future__ import annotations

import math

import numpy as np

from tolalloc.study.steps import SERIES, decimals


def round_down(T, kinds, settings, lower=None) -> np.ndarray:
    """Round half-widths down to the drawing step (or the preferred-number series).

    Parameters
    ----------
    T : array_like, shape (F,)
        Half-widths, drawing units, positive.
    kinds : sequence of str, length F
        ``"linear"`` or ``"angular"`` for each half-width (its step).
    settings : AllocationSettings
        The study's steps and series.
    lower : array_like, shape (F,), optional
        Bounds the result may not go below: where rounding down would, the
        bound itself is returned (tighter than ``T``, so the budget still holds).

    Returns
    -------
    ndarray, shape (F,)
    """
    out = np.array(
        [_down(float(t), kind, settings) for t, kind in zip(np.asarray(T), kinds, strict=True)]
    )
    return out if lower is None else np.maximum(out, lower)


def _down(t: float, kind: str, settings) -> float:
    if settings.series is not None:
        # 10 closes the decade: a t a hair under 100 rounds to 100, not to 90.
        exponent = math.floor(math.log10(t))
        candidates = [
            round(v * 10.0**exponent, decimals(v) - exponent)
            for v in SERIES[settings.series] + (10.0,)
        ]
        return max(c for c in candidates if c <= t * (1 + 1e-12))
    step = settings.step(kind)
    # The solver's optimum may sit a hair under a step: do not lose the step.
    return round(math.floor(t / step * (1 + 1e-6)) * step, decimals(step))
