"""Object points a command is given, checked as the loader checks ``[field]``: below
the camera by more than the focal length, and scanned within the rail's travel."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from tolalloc import arguments
from tolalloc.errors import ParameterError, StudyError
from tolalloc.study.reader import MAX_COORD_MM

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from tolalloc.study.loader import Study


def check_points(
    study: Study, points: ArrayLike, path: str | None = None, parameter: str = "points"
) -> np.ndarray:
    """Object points checked as the loader checks ``[field]``.

    Parameters
    ----------
    study : Study
        The loaded study.
    points : array_like, shape (m, 2)
        Object points, mm.
    path : str, optional
        The file they came from: a fault is then a StudyError naming it.
    parameter : str
        The argument they came in, named by a ParameterError.

    Returns
    -------
    ndarray, shape (m, 2)
        The points, as floats.

    Raises
    ------
    ParameterError or StudyError
        A coordinate beyond +-1e6 mm, a point nearer than the focal length to the
        camera, or one scanned at a rail position outside the rail's travel.
    """
    P = arguments.points(parameter, points)
    message = _problem(study, P)
    if message is None:
        return P
    if path is not None:
        raise StudyError(message, path)
    raise ParameterError(parameter, message)


def _problem(study: Study, P: np.ndarray) -> str | None:
    """What is wrong with points ``P`` (m, 2), or None."""
    if np.abs(P).max() > MAX_COORD_MM:  # their images overflow
        return f"expected coordinates within +-{MAX_COORD_MM:g} mm, got {np.abs(P).max():g}"
    q, _, z_c = study.model.camera_points(np.zeros((1, len(study.sources))), P)
    f = study.camera.focal_length_mm
    rail = study.chain.rail_joint
    lo, hi = rail.travel_mm
    message = None
    if np.any(z_c + f >= 0):
        message = f"every point must lie more than the focal length ({f} mm) below the camera"
    elif q.min() < lo or q.max() > hi:
        i = int(np.argmax((q[0] < lo) | (q[0] > hi)))
        message = (
            f"point {i + 1} ({P[i, 0]:g}, {P[i, 1]:g}) mm is scanned at rail position "
            f"{q[0, i]:g} mm, outside the travel [{lo:g}, {hi:g}] of {rail.name}"
        )
    return message
