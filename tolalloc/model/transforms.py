"""Homogeneous transforms as plain ndarrays, batched over a leading axis.

Convention (used by every module): a transform named ``a2b`` maps coordinates
in frame ``a`` to coordinates in frame ``b``. An error transform of one joint is

    E = Trans(delta_x, delta_y, delta_z) @ Rz(eps_z) @ Ry(eps_y) @ Rx(eps_x)

(extrinsic rotations about x, then y, then z: scipy's ``from_euler("xyz")``,
which the tests use as the oracle for :func:`rotation_xyz`).
To first order the rotation order does not matter; it only fixes the exact
second-order terms.
"""

from __future__ import annotations

import numpy as np

#: Component order of a joint's six error sources.
COMPONENTS = ("delta", "delta", "delta", "eps", "eps", "eps")
AXES = ("x", "y", "z", "x", "y", "z")


def translation(offset):
    """Pure translations.

    Parameters
    ----------
    offset : array_like, shape (..., 3)
        Translation in mm.

    Returns
    -------
    T : ndarray, shape (..., 4, 4)
    """
    offset = np.asarray(offset, dtype=float)
    T = np.zeros(offset.shape[:-1] + (4, 4))
    T[..., [0, 1, 2, 3], [0, 1, 2, 3]] = 1.0
    T[..., :3, 3] = offset
    return T


def rotation_xyz(angles):
    """``Rz(c) @ Ry(b) @ Rx(a)`` for angles ``(..., 3)`` = ``(a, b, c)`` in rad.

    Built from sines and cosines directly: scipy's quaternion route costs about
    15x more and this is the exact model's hot path.

    Returns
    -------
    R : ndarray, shape (..., 3, 3)
    """
    angles = np.asarray(angles, dtype=float)
    ca, cb, cc = np.moveaxis(np.cos(angles), -1, 0)
    sa, sb, sc = np.moveaxis(np.sin(angles), -1, 0)
    R = np.empty(angles.shape[:-1] + (3, 3))
    R[..., 0, 0] = cb * cc
    R[..., 0, 1] = sa * sb * cc - ca * sc
    R[..., 0, 2] = ca * sb * cc + sa * sc
    R[..., 1, 0] = cb * sc
    R[..., 1, 1] = sa * sb * sc + ca * cc
    R[..., 1, 2] = ca * sb * sc - sa * cc
    R[..., 2, 0] = -sb
    R[..., 2, 1] = sa * cb
    R[..., 2, 2] = ca * cb
    return R


def rotate_xyz(angles, x, y, z, inverse=False):
    """Apply ``Rz @ Ry @ Rx`` (or its inverse) to vectors given by components.

    Elementwise over broadcastable arrays: for per-point rotations this avoids
    building (..., 3, 3) matrices.

    Parameters
    ----------
    angles : sequence of 3 ndarrays
        ``(a, b, c)`` about x, y, z in rad, each broadcastable to the components
        (a per-machine constant costs its trigonometry once per machine).
    x, y, z : ndarray, shape (...)
    inverse : bool
        Apply the transpose ``Rx^T @ Ry^T @ Rz^T`` instead.

    Returns
    -------
    x, y, z : ndarray, shape (...)
    """
    a, b, c = angles
    if inverse:
        a, b, c = -a, -b, -c
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)

    def about_x(x, y, z):
        return x, ca * y - sa * z, sa * y + ca * z

    def about_y(x, y, z):
        return cb * x + sb * z, y, cb * z - sb * x

    def about_z(x, y, z):
        return cc * x - sc * y, sc * x + cc * y, z

    steps = (about_z, about_y, about_x) if inverse else (about_x, about_y, about_z)
    for step in steps:
        x, y, z = step(x, y, z)
    return x, y, z


def error_transform(errors):
    """Error transforms of one joint for a batch of error vectors.

    Parameters
    ----------
    errors : array_like, shape (n, 6)
        ``[delta_x, delta_y, delta_z, eps_x, eps_y, eps_z]`` in mm and rad.

    Returns
    -------
    E : ndarray, shape (n, 4, 4)
    """
    errors = np.atleast_2d(np.asarray(errors, dtype=float))
    E = np.zeros((errors.shape[0], 4, 4))
    E[:, :3, :3] = rotation_xyz(errors[:, 3:])
    E[:, :3, 3] = errors[:, :3]
    E[:, 3, 3] = 1.0
    return E


def invert(T):
    """Inverse of rigid transforms, shape (..., 4, 4), without a general solve."""
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    inv = np.zeros_like(T)
    inv[..., :3, :3] = Rt
    inv[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    inv[..., 3, 3] = 1.0
    return inv


def apply(T, points):
    """Apply transforms ``(n, 4, 4)`` to points ``(m, 3)``; returns ``(n, m, 3)``."""
    return np.einsum("nij,mj->nmi", T[:, :3, :3], points) + T[:, None, :3, 3]


def generator_action(component, vectors):
    """Derivative of ``E @ r`` with respect to one error component at E = I.

    Parameters
    ----------
    component : int
        0-2 translation along x, y, z; 3-5 rotation about x, y, z.
    vectors : ndarray, shape (m, 3)
        Points ``r`` in the joint's frame, mm.

    Returns
    -------
    d : ndarray, shape (m, 3)
        mm per mm (translation) or mm per rad (rotation).
    """
    d = np.zeros_like(vectors)
    if component < 3:
        d[:, component] = 1.0
        return d
    axis = np.zeros(3)
    axis[component - 3] = 1.0
    return np.cross(axis, vectors)
