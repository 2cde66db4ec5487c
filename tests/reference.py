"""An independent, deliberately plain implementation of a line-scan machine, for
checking tolalloc's vectorised model: one point and one machine at a time,
vectors walked joint by joint (no 4x4 products), crossing found by brentq."""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq
from scipy.spatial.transform import Rotation


def _joint_errors(errors, k):
    e = errors[6 * k : 6 * k + 6]

    return e[:3], Rotation.from_euler("xyz", e[3:]).as_matrix()


def object_point_in_camera(spec, errors, p, q):
    """spec: dict(object=[(name, offset, prismatic)], camera=[...]); errors (S,) mm/rad,
    or a function of the rail position q returning them."""
    errors = errors(q) if callable(errors) else errors
    v = np.array([p[0], p[1], 0.0])
    n_obj = len(spec["object"])
    for k in reversed(range(n_obj)):  # object frame up to the base
        _, offset, prismatic = spec["object"][k]
        delta, R = _joint_errors(errors, k)
        v = R @ v + delta + np.asarray(offset, float)
        if prismatic:
            v = v + np.array([q, 0.0, 0.0])
    for i, (_, offset, prismatic) in enumerate(spec["camera"]):  # base down to the camera
        delta, R = _joint_errors(errors, n_obj + i)
        v = v - np.asarray(offset, float)
        if prismatic:
            v = v - np.array([q, 0.0, 0.0])
        v = R.T @ (v - delta)
    return v


def crossing(spec, errors, p, travel=(-1000.0, 1000.0)):
    return brentq(lambda q: object_point_in_camera(spec, errors, p, q)[0], *travel, xtol=1e-14)


def image(spec, camera, errors, p, n_sources=None):
    """Image (x object mm, y image mm) of object point p on one machine."""
    f, k1 = camera
    zero = np.zeros(n_sources if callable(errors) else len(errors))
    q = crossing(spec, errors, p)
    # Nominal machine: rail position is affine in object x; invert it for image x.
    q0, q1 = crossing(spec, zero, (0.0, p[1])), crossing(spec, zero, (1.0, p[1]))
    x_img = (q - q0) / (q1 - q0)
    c = object_point_in_camera(spec, errors, p, q)
    w = c[1] / (c[2] + f)
    return x_img, f * w + k1 * f * w**3


def image_error(spec, camera, errors, p, n_sources=None):
    zero = np.zeros(n_sources if callable(errors) else len(errors))
    a, b = image(spec, camera, errors, p, n_sources), image(spec, camera, zero, p)
    return a[0] - b[0], a[1] - b[1]
