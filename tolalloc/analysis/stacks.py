"""Analytical tolerance stacks from the first-order model, in pixels."""

from __future__ import annotations

import numpy as np

from tolalloc.analysis.moments import rail_table_shift_px, source_bands
from tolalloc.analysis.sensitivity import jacobian_px

BENDER = 1.5


def calibrated_stacks(study, coverage: float = 3.0) -> dict[str, np.ndarray]:
    """The first-order stacks of the residual after the study's calibration.

    Profiles enter as their terms (:func:`tolalloc.analysis.calibration.first_order`).

    Returns
    -------
    dict
        ``wc_px``, ``rss_px``, ``bender_px``: arrays of shape (2, m) over the
        field; ``length_rss_um``: shape (k,), one per measurand (empty without).
    """
    from tolalloc.analysis import calibration  # imports this package's sensitivity

    cal = study.calibration
    fo = calibration.first_order(study, cal)
    out = {
        f"{k}_px": calibration.to_pixels(study, v) for k, v in fo.stacks(coverage, BENDER).items()
    }
    lengths = calibration.length_stacks(study, cal, coverage) if cal.measurands else np.zeros(0)
    return out | {"length_rss_um": lengths}


def stacks(study, points=None) -> dict[str, np.ndarray]:
    """Worst-case, RSS and Bender-inflated RSS stacks at every field point.

    Each is a mean-shift term plus a spread term over the half-bands ``t_i``:
    ``|sum a_i c_i + r| + sum |a_i| t_i`` (worst case, ``c_i`` the centre of
    source i's range), ``|sum a_i mu_i + r| + sqrt(sum a_i^2 t_i^2)`` (RSS,
    ``mu_i`` its actual mean) or RSS with the root-sum-square times 1.5
    (Bender). ``r`` is the measured rail tables' shift of the point
    (:func:`~tolalloc.analysis.moments.rail_table_shift_px`).

    Parameters
    ----------
    study : Study
    points : ndarray, shape (m, 2), optional
        Object points in mm; the study's field by default.

    Returns
    -------
    dict
        ``wc_px``, ``rss_px``, ``bender_px``: arrays of shape (2, m), x and y.
    """
    J = jacobian_px(study, points)
    bands = source_bands(study)
    tables = rail_table_shift_px(study, points)
    rss = np.sqrt((J * bands.half) ** 2 @ np.ones(len(bands.half)))
    shift = np.abs(J @ bands.mean + tables)
    return {
        "wc_px": np.abs(J @ bands.centre + tables) + np.abs(J) @ bands.half,
        "rss_px": shift + rss,
        "bender_px": shift + BENDER * rss,
    }
