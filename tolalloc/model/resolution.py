"""Whether a field's scan positions can see a periodic rail profile.

Each field point is imaged at one rail position ``q``, so a periodic running
error ``A sin(2 pi q / p + phi)`` enters that point with the phase
``(q mod p) / p`` only. The worst over the field, which is what the Monte Carlo
tests against the budget, sees the profile at those phases and nowhere else. A
field whose x spacing is a multiple of the period folds every point onto one
phase: a machine's error then reads ``A |sin phi|`` at every point instead of
reaching ``A``.

The criterion: fold the distinct scan positions onto one period and measure the
largest gap ``g`` (a fraction of the period) between neighbouring phases round
the circle. Every phase of the profile then lies within ``g / 2`` of a sampled
one, so the worst over the field of the profile alone is at least
``A cos(pi g)`` whatever the machine's phase. The field resolves the profile
when ``g <= 1 / min_phases``: with the default 4, as if sampled four times a
period (at least ``cos(pi / 4) = 71 %`` of the amplitude; 8 gives 92 %). A
coarse field passes when its positions are not commensurate with the period,
for its phases then spread over the cycle.
"""

from __future__ import annotations

import numpy as np

from tolalloc.errors import ParameterError

#: Phases (fractions of a period) closer than this count as one.
PHASE_TOLERANCE = 1e-9


def phase_gap(positions_mm, period_mm: float) -> tuple[int, float]:
    """Distinct phases of scan positions on a period, and their largest gap.

    Parameters
    ----------
    positions_mm : array_like, shape (m,)
        Rail positions (mm) at which the field's points are scanned.
    period_mm : float
        The profile's period, mm.

    Returns
    -------
    phases : int
        Number of distinct phases ``(q mod period) / period``.
    gap : float
        Largest gap between neighbouring phases round the circle, as a fraction
        of the period: 1 for a single phase, ``1 / k`` for ``k`` evenly spread.
    """
    q = np.asarray(positions_mm, dtype=float).ravel()
    if q.size == 0 or not np.all(np.isfinite(q)):
        raise ParameterError("positions_mm", "expected a non-empty array of finite positions")
    if not (np.isfinite(period_mm) and period_mm > 0):
        raise ParameterError("period_mm", f"expected a positive period, got {period_mm}")
    phase = np.sort(np.mod(q / period_mm, 1.0))
    gaps = np.diff(phase, append=phase[0] + 1.0)  # the last gap wraps round the circle
    distinct = int(np.count_nonzero(gaps > PHASE_TOLERANCE))
    return max(distinct, 1), float(gaps.max())


def periodic_resolution_warnings(
    positions_mm, period_mm: float, name: str = "a periodic profile", min_phases: int = 4
) -> list[str]:
    """Warnings when scan positions cannot resolve a periodic rail profile.

    Parameters
    ----------
    positions_mm : array_like, shape (m,)
        Rail positions (mm) at which the field's points are scanned on the
        error-free machine (``q`` of :meth:`ErrorModel.camera_points`).
    period_mm : float
        The profile's period, mm.
    name : str
        The source, for the message.
    min_phases : int
        The field resolves the profile when the largest gap between its
        phases is at most ``1 / min_phases`` of a period (see the module).

    Returns
    -------
    list of str
        Empty when the field resolves the profile, else one message saying
        why not and how little of the amplitude the field may see.
    """
    if int(min_phases) != min_phases or min_phases < 2:
        raise ParameterError("min_phases", f"expected an integer of at least 2, got {min_phases}")
    phases, gap = phase_gap(positions_mm, period_mm)
    if gap <= 1.0 / min_phases + PHASE_TOLERANCE:
        return []
    seen = max(np.cos(np.pi * gap), 0.0)
    positions = np.unique(np.asarray(positions_mm, dtype=float))
    if phases < len(positions):
        why = (
            f"the field's {len(positions)} scan positions are commensurate with its "
            f"{period_mm:g} mm period and fold onto {phases} phase{'s' * (phases > 1)}"
        )
    else:
        why = (
            f"the phases of the field's {phases} scan positions leave a gap of "
            f"{gap:.0%} of its {period_mm:g} mm period"
        )
    return [
        f"{name}: {why}, so the worst over the field may see as little as {seen:.0%} of the "
        f"profile's amplitude; scan at x spacings of at most {period_mm / min_phases:g} mm, "
        f"or at a spacing that is not commensurate with the period"
    ]
