"""Analytical tolerance stacks from the first-order model, in pixels."""

from __future__ import annotations

import numpy as np

from tolalloc.analysis.moments import source_bands
from tolalloc.analysis.sensitivity import jacobian_px

BENDER = 1.5



def stacks(study, points=None):
    """Worst-case, RSS and Bender-inflated RSS stacks at every field point.

    Each is ``|sum a_i mu_i|`` (the mean shift) plus a spread term over the
    half-bands ``t_i``: ``sum |a_i| t_i`` (worst case), ``sqrt(sum a_i^2 t_i^2)``
    (RSS) or 1.5 times that (Bender).

    Returns
    -------
    dict
        ``wc_px``, ``rss_px``, ``bender_px``: arrays of shape (2, m), x and y.
    """
    J = jacobian_px(study, points)
    mean, half, _ = source_bands(study)
    shift = np.abs(J @ mean)
    rss = np.sqrt((J * half) ** 2 @ np.ones(len(half)))
    return {
        "wc_px": shift + np.abs(J) @ half,
        "rss_px": shift + rss,
        "bender_px": shift + BENDER * rss,
    }
