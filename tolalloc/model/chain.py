"""The kinematic chain: two branches of joints from the base, one to the object
and one to the camera, with exactly one prismatic joint (the guide rail).

A fixed joint ``j`` contributes ``Trans(offset_j) @ E_j`` to its branch; the rail
contributes ``Trans(offset) @ Trans(q * x) @ E_rail`` where ``q`` is the rail
position in mm. Each joint carries six error sources (see
:mod:`tolalloc.model.transforms` for the error transform's convention). Nominal joints
are pure offsets, so the nominal camera and object frames are parallel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tolalloc.model.transforms import AXES, COMPONENTS, error_transform, invert, translation

RAIL_AXIS = np.array([1.0, 0.0, 0.0])


@dataclass(frozen=True)
class Joint:
    """One joint: a fixed offset, or the prismatic rail travelling along its x."""

    name: str
    offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    prismatic: bool = False
    travel_mm: tuple[float, float] | None = None

    @property
    def sources(self) -> list[str]:
        return [f"{c}{self.name}{a}" for c, a in zip(COMPONENTS, AXES, strict=True)]


@dataclass(frozen=True)
class Chain:
    """Base-to-object and base-to-camera branches, each an ordered tuple of joints."""

    object: tuple[Joint, ...]
    camera: tuple[Joint, ...]

    @property
    def joints(self) -> tuple[Joint, ...]:
        return self.object + self.camera

    @property
    def sources(self) -> list[str]:
        """Source names in model order: joint by joint, delta x, y, z then eps x, y, z."""
        return [s for j in self.joints for s in j.sources]

    @property
    def rail(self) -> tuple[str, int]:
        """Branch (``"object"`` or ``"camera"``) and index of the prismatic joint."""
        for branch in ("object", "camera"):
            for i, joint in enumerate(getattr(self, branch)):
                if joint.prismatic:
                    return branch, i
        raise ValueError("chain has no prismatic joint")

    @property
    def rail_joint(self) -> Joint:
        branch, i = self.rail
        return getattr(self, branch)[i]

    def _errors_by_joint(self, errors):
        errors = np.atleast_2d(np.asarray(errors, dtype=float))
        return [errors[:, 6 * k : 6 * k + 6] for k in range(len(self.joints))]

    def _branch_products(self, branch, errs):
        """``(pre, rail_error, rest)`` of a branch, each (n, 4, 4).

        The branch is ``pre @ Trans(q x) @ rail_error @ rest``; without the rail
        in the branch, ``pre`` is the whole product and the others are I.
        """
        n = errs[0].shape[0]
        eye = np.broadcast_to(np.eye(4), (n, 4, 4))
        pre, rail_error, rest = eye.copy(), eye, None
        for joint, e in zip(getattr(self, branch), errs, strict=True):
            if joint.prismatic:
                pre = pre @ translation(joint.offset_mm)
                rail_error, rest = error_transform(e), eye
            elif rest is None:
                pre = pre @ translation(joint.offset_mm) @ error_transform(e)
            else:
                rest = rest @ translation(joint.offset_mm) @ error_transform(e)
        return pre, rail_error, eye if rest is None else rest

    def rail_split(self, errors):
        """The object-to-camera map around the rail, for errors that vary along it.

        Parameters
        ----------
        errors : array_like, shape (n, 6 * n_joints)
            Error vectors in mm and rad; the rail's own six entries are used as
            its error transform, so pass zeros there to apply a profile instead.

        Returns
        -------
        A, B : ndarray, shape (n, 4, 4)
            For a rail in the object branch, ``p_camera = A @ (q x + E_rail @ B @ p)``;
            in the camera branch, ``p_camera = A @ E_rail^-1 @ (B @ p - q x)``.
        branch : str
            ``"object"`` or ``"camera"``.
        """
        errs = self._errors_by_joint(errors)
        n_obj = len(self.object)
        o_pre, o_rail, o_rest = self._branch_products("object", errs[:n_obj])
        c_pre, c_rail, c_rest = self._branch_products("camera", errs[n_obj:])
        if self.rail[0] == "object":
            return invert(c_pre) @ o_pre, o_rail @ o_rest, "object"
        return invert(c_rail @ c_rest), invert(c_pre) @ o_pre, "camera"

    def object2camera_affine(self, errors):
        """The object-to-camera map as an affine function of the rail position.

        Parameters
        ----------
        errors : array_like, shape (n, 6 * n_joints)
            Error vectors in mm and rad, in :attr:`sources` order, constant
            along the rail.

        Returns
        -------
        M : ndarray, shape (n, 4, 4)
            ``object2camera`` at rail position 0.
        d : ndarray, shape (n, 3)
            Camera-frame motion of an object point per mm of rail travel, so that
            ``p_camera(q) = M @ p + q * d``.
        """
        A, B, branch = self.rail_split(errors)
        sign = 1.0 if branch == "object" else -1.0
        return A @ B, sign * A[:, :3, :3] @ RAIL_AXIS

    def nominal_frames(self, q):
        """Nominal ``frame2base`` of every joint's error frame at rail positions ``q``.

        Parameters
        ----------
        q : ndarray, shape (m,)
            Rail positions, mm.

        Returns
        -------
        frames : ndarray, shape (n_joints, m, 4, 4)
            Frame in which each joint's error transform acts, to base.
        object2base, camera2base : ndarray, shape (m, 4, 4)
        """
        q = np.asarray(q, dtype=float)
        frames = []
        ends = {}
        for branch in ("object", "camera"):
            T = np.broadcast_to(np.eye(4), q.shape + (4, 4))
            for joint in getattr(self, branch):
                T = T @ translation(joint.offset_mm)
                if joint.prismatic:
                    T = T @ translation(q[:, None] * RAIL_AXIS)
                frames.append(T)
            ends[branch] = T
        return np.stack(frames), ends["object"], ends["camera"]
