"""The error model: error vectors to image errors, exactly and to first order.

Exact: full transforms (:mod:`tolalloc.model.chain`), the rail position where each
object point crosses the camera's view plane, and the distorted projection.
First order: the analytic Jacobian at zero error, built from the joints'
generators rather than by differencing the exact model.

Image errors follow paper eq. (12): ``x`` is the scan coordinate in object mm
(the rail position of the crossing, signed so that the ideal image x equals
the object x), ``y`` the along-line coordinate in image-plane mm.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor, wait

import numpy as np

from tolalloc.errors import ParameterError
from tolalloc.model.camera import LineScanCamera
from tolalloc.model.chain import Chain
from tolalloc.model.kernel_inputs import ChainFrames, Imaging
from tolalloc.model.profiles import RailProfiles
from tolalloc.model.transforms import generator_action, invert, rotate_xyz

#: Steps of the crossing solve once rail errors vary with rail position: one
#: Newton step with the profile-free slope, then secant steps, which converge
#: superlinearly even where a steep pitch profile tilts the slope by percent.
#: The count is fixed so that results never depend on the batch.
NEWTON_STEPS = 4
#: Most Newton steps per point in the kernel, which stops each point once solved
#: (two on the paper's rail); past the first few, bracketed, so halving at worst
#: (see :func:`tolalloc.model.kernels._newton_bracketed`).
MAX_PASSES = 64
#: Fewer machines than this per thread are not worth a thread.
MIN_MACHINES_PER_THREAD = 64
#: Fields whose error-free image is kept, and the most points of one kept beside the last.
KEPT_FIELDS = 4
KEPT_POINTS = 1 << 16


_POOL: list = []  # [(process id, threads, pool)]


def _helpers(count: int) -> ThreadPoolExecutor:
    """A pool of at least ``count`` threads for the profile kernel's ranges, kept for
    the process: the largest asked for so far (idle threads cost nothing), and a new
    one in a forked child, whose copy of the parent's pool has no threads behind it."""
    kept = _POOL[0] if _POOL else None
    if kept is None or kept[0] != os.getpid() or kept[1] < count:
        kept = (os.getpid(), count, ThreadPoolExecutor(count, thread_name_prefix="tolalloc"))
        _POOL[:] = [kept]
    return kept[2]


def _as_points(points):
    return np.column_stack([(P := _points_2d(points))[:, 0], P[:, 1], np.zeros(len(P))])


def _points_2d(points) -> np.ndarray:
    """Object points as (m, 2) floats; another shape is refused, not read otherwise."""
    P = np.atleast_2d(np.asarray(points, dtype=float))
    if P.ndim != 2 or P.shape[1] != 2:
        raise ParameterError("points", f"expected x_mm, y_mm of shape (m, 2), got {P.shape}")
    return P


class ErrorModel:
    """Image error of a line-scan machine as a function of its error sources.

    Parameters
    ----------
    chain : Chain
    camera : LineScanCamera
    """

    def __init__(self, chain: Chain, camera: LineScanCamera):
        self.chain = chain
        self.camera = camera
        self.sources = chain.sources
        M, d = chain.object2camera_affine(np.zeros((1, len(self.sources))))
        self._d_nominal = d[0]
        # Camera x of the object origin at q = 0: fixes where image x = object x.
        self._x_origin = M[0, 0, 3]
        self._ideal = ()

    def camera_points(self, errors, points, rail=None):
        """Camera-frame coordinates of object points at their view-plane crossing.

        Parameters
        ----------
        errors : array_like, shape (n, S)
            Error vectors in mm and rad, in :attr:`sources` order.
        points : array_like, shape (m, 2)
            Object points ``(x, y)`` in mm, on the object's z = 0 plane.
        rail : callable, optional
            Rail running errors that vary along the travel: ``rail(q, constant)``
            maps rail positions (n, m) and constants (n, 6) to the rail's six
            errors in mm and rad, a list of arrays broadcastable to (n, m), as
            :class:`~tolalloc.model.profiles.RailProfiles` does; they add to the
            rail's entries of ``errors``.

        Returns
        -------
        q : ndarray, shape (n, m)
            Rail position at the crossing, mm.
        y_c, z_c : ndarray, shape (n, m)
            Camera-frame coordinates there, mm.
        """
        if rail is not None:
            return self._camera_points_along_rail(errors, points, rail)
        M, d = self.chain.object2camera_affine(errors)
        P = _as_points(points)
        R = M[:, :3, :3]
        # Only the camera x row is needed to locate the crossing.
        x0 = np.einsum("mj,nj->nm", P, R[:, 0]) + M[:, None, 0, 3]
        q = -x0 / d[:, None, 0]
        y_c = np.einsum("mj,nj->nm", P, R[:, 1]) + M[:, None, 1, 3] + q * d[:, None, 1]
        z_c = np.einsum("mj,nj->nm", P, R[:, 2]) + M[:, None, 2, 3] + q * d[:, None, 2]
        return q, y_c, z_c

    def _camera_points_along_rail(self, errors, points, rail):
        cols = self._rail_columns
        errors = np.array(errors, dtype=float, ndmin=2)
        constant = errors[:, cols]
        errors[:, cols] = 0.0  # the rail's transform is applied point by point below
        A, B, branch = self.chain.rail_split(errors)
        P = _as_points(points)
        w = np.einsum("mj,nij->inm", P, B[:, :3, :3]) + B[:, :3, 3].T[:, :, None]
        a = [[A[:, i, j, None] for j in range(4)] for i in range(3)]

        def rail_frame(q):
            """Camera-side vector before A, components (n, m) each."""
            dx, dy, dz, *angles = rail(q, constant)
            if branch == "object":
                x, y, z = rotate_xyz(angles, *w)
                return x + dx + q, y + dy, z + dz
            return rotate_xyz(angles, w[0] - dx - q, w[1] - dy, w[2] - dz, inverse=True)

        def camera(v, i):
            return a[i][0] * v[0] + a[i][1] * v[1] + a[i][2] * v[2] + a[i][3]

        nominal = (1.0 if branch == "object" else -1.0) * a[0][0]  # d x_c / d q, no profiles
        q_prev = -camera(w, 0) / nominal
        f_prev = camera(rail_frame(q_prev), 0)
        q = q_prev - f_prev / nominal
        for _ in range(NEWTON_STEPS - 1):
            f = camera(rail_frame(q), 0)
            with np.errstate(divide="ignore", invalid="ignore"):
                secant = (f - f_prev) / (q - q_prev)
            # Near convergence the secant is rounding noise: fall back to the nominal slope.
            usable = np.abs(secant / nominal - 1.0) < 0.5
            q_prev, f_prev = q, f
            q = q - f / np.where(usable, secant, nominal)
        v = rail_frame(q)
        return q, camera(v, 1), camera(v, 2)

    def _kernel_inputs(self, points, x_ideal, y_ideal) -> tuple[ChainFrames, Imaging]:
        """What both kernels read besides the errors: the chain's frames and the imaging."""
        chain = self.chain
        offsets = np.array([j.offset_mm for j in chain.joints] + [(0.0, 0.0, 0.0)], dtype=float)
        frames = ChainFrames(
            offsets=offsets,
            n_object=len(chain.object),
            rail=[j.prismatic for j in chain.joints].index(True),
        )
        P = np.atleast_2d(np.asarray(points, dtype=float))
        imaging = Imaging(
            px=np.ascontiguousarray(P[:, 0]),
            py=np.ascontiguousarray(P[:, 1]),
            focal_length_mm=float(self.camera.focal_length_mm),
            k1=float(self.camera.k1),
            x_ideal=x_ideal,
            y_ideal=y_ideal,
            d_nominal=float(self._d_nominal[0]),
            x_origin=float(self._x_origin),
        )
        return frames, imaging

    def _profile_kernel(self, errors, points, rail, x_ideal, y_ideal, out=None):
        from tolalloc.model import kernels

        errors = np.ascontiguousarray(np.atleast_2d(errors), dtype=float)
        if errors.ndim != 2 or errors.shape[1] != len(self.sources) or len(errors) != rail.n:
            raise ValueError(
                f"errors must be ({rail.n}, {len(self.sources)}) for this rail and chain,"
                f" got {errors.shape}"
            )
        packed = rail.packed()  # the kernel adds the rail's static errors from errors
        frames, imaging = self._kernel_inputs(points, x_ideal, y_ideal)
        camera = kernels.riding_camera(frames)
        n, m = errors.shape[0], len(imaging.px)
        out_x, out_y = (np.empty((n, m)), np.empty((n, m))) if out is None else out

        unsolved = np.zeros(n, dtype=np.bool_)

        def rows(bounds):
            kernels.profile_image_error(
                errors, frames, imaging, packed, kernels.FAST_PASSES, *bounds, out_x, out_y,
                unsolved, None, camera,
            )  # fmt: skip

        # Contiguous ranges of machines in threads (the kernel releases the GIL);
        # a machine's numbers do not depend on its range.
        threads = max(1, min(kernels.threads(), n // MIN_MACHINES_PER_THREAD))
        edges = np.linspace(0, n, threads + 1).astype(int)
        ranges = list(zip(edges[:-1], edges[1:], strict=True))
        # The first range here, the others in threads kept from call to call: starting
        # threads for every call cost more than the kernel of a small block.
        pool = _helpers(threads - 1) if threads > 1 else None
        others = [pool.submit(rows, r) for r in ranges[1:]]
        try:
            rows(ranges[0])
        finally:
            wait(others)  # no thread writes into the outputs once this returns or raises
        for done in others:
            done.result()
        if unsolved.any():  # rare: a profile that nearly stops the scan; see the kernel
            flagged = np.flatnonzero(unsolved)
            kernels.profile_image_error(
                errors, frames, imaging, packed, MAX_PASSES, flagged[0], flagged[-1] + 1,
                out_x, out_y, unsolved, True, camera,
            )  # fmt: skip
        return out_x, out_y

    def _kernel(self, errors, points, x_ideal, y_ideal):
        from tolalloc.model import kernels

        errors = np.ascontiguousarray(np.atleast_2d(errors), dtype=float)
        return kernels.image_error(errors, *self._kernel_inputs(points, x_ideal, y_ideal))

    @property
    def _rail_columns(self):
        return [self.sources.index(s) for s in self.chain.rail_joint.sources]

    def image(self, errors, points, rail=None):
        """Image coordinates ``(x_mm, y_mm)``, each (n, m): x object mm, y image mm."""
        q, y_c, z_c = self.camera_points(errors, points, rail)
        x_img = -q * self._d_nominal[0] - self._x_origin
        return x_img, self.camera.project(y_c, z_c)

    def _ideal_image(self, points):
        """:meth:`image` of the error-free machine, (1, m) each; the last fields' are kept.

        A Monte Carlo run asks for the same field's ideal image once a block (a
        calibrated one for its target's and its judged points' in turn): the numpy
        path costs about as much per block as a tenth of the model. The last field
        is kept whatever its size, up to :data:`KEPT_FIELDS` - 1 used before it if small
        (the least recently used goes first).
        """
        P = _points_2d(points)
        kept = self._ideal  # most recently used first; one tuple: a thread reads old or new
        for k, (field, ideal) in enumerate(kept):
            if field.shape == P.shape and np.array_equal(field, P):
                if k:
                    self._ideal = (kept[k], *kept[:k], *kept[k + 1 :])
                return ideal
        ideal = self.image(np.zeros((1, len(self.sources))), P)
        small = [e for e in kept if len(e[0]) <= KEPT_POINTS][: KEPT_FIELDS - 1]
        self._ideal = ((P.copy(), ideal), *small)
        return ideal

    def image_error(self, errors, points, rail=None):
        """Exact image error ``(err_x_mm, err_y_mm)``, each (n, m); paper eq. (12).

        See :meth:`camera_points` for the arguments. Errors constant along the
        rail take the fused kernel of :mod:`tolalloc.model.kernels`.
        """
        self._check_errors(errors)
        x_ideal, y_ideal = self._ideal_image(points)
        if rail is None:
            return self._kernel(errors, points, x_ideal[0], y_ideal[0])
        if isinstance(rail, RailProfiles):
            return self._profile_kernel(errors, points, rail, x_ideal[0], y_ideal[0])
        x_img, y_img = self.image(errors, points, rail)
        return x_img - x_ideal, y_img - y_ideal

    def _check_errors(self, errors) -> None:
        """Error vectors of shape (n, S) (or one, (S,)): another width would be read as
        other machines' values (a (2, 35) array took machine 1's first as machine 0's last)."""
        shape = np.shape(errors)
        if len(shape) not in (1, 2) or shape[-1] != len(self.sources):
            raise ParameterError(
                "errors",
                f"expected error vectors of shape (n, {len(self.sources)}) in the order of "
                f"sources, got {shape}",
            )

    def image_error_array(self, errors, points, rail=None) -> np.ndarray:
        """:meth:`image_error` as one array ``(2, n, m)``, mm: the same numbers as
        ``np.stack(image_error(...))``, which the profile kernel writes in place (no copy)."""
        self._check_errors(errors)
        if isinstance(rail, RailProfiles):
            x_ideal, y_ideal = self._ideal_image(points)
            n, m = np.atleast_2d(errors).shape[0], len(x_ideal[0])
            out = np.empty((2, n, m))
            self._profile_kernel(errors, points, rail, x_ideal[0], y_ideal[0], out)
            return out
        return np.stack(self.image_error(errors, points, rail))

    def pixel_error(self, errors, points, rail=None):
        """Exact image error in pixels, as :meth:`image_error` over the camera's pitches.

        Parameters
        ----------
        errors : array_like, shape (n, S)
            Error vectors in mm and rad, in :attr:`sources` order.
        points : array_like, shape (m, 2)
            Object points ``(x, y)`` in mm.
        rail : RailProfiles or callable, optional
            Rail errors along the travel, as for :meth:`camera_points`.

        Returns
        -------
        ndarray, shape (2, n, m)
            x error in scan lines, y error in sensor pixels: the same numbers as
            ``np.stack(camera.to_pixels(*image_error(...)))``, built in one array
            (the profile kernel writes into it) and scaled in place.
        """
        out = self.image_error_array(errors, points, rail)
        return self.camera.to_pixels(out[0], out[1], out=out)

    def jacobian(self, points):
        """First-order sensitivities of image error at zero error.

        Returns
        -------
        J : ndarray, shape (2, m, S)
            ``J[0]`` d err_x / d source in object mm per mm or per rad; ``J[1]``
            d err_y / d source in image-plane mm per mm or per rad.
        """
        P = _as_points(points)
        zero = np.zeros((1, len(self.sources)))
        q0, y_c, z_c = (a[0] for a in self.camera_points(zero, P[:, :2]))
        frames, object2base, camera2base = self.chain.nominal_frames(q0)
        p_base = np.einsum("mij,mj->mi", object2base[:, :3, :3], P) + object2base[:, :3, 3]
        base2camera = invert(camera2base)
        n_obj = len(self.chain.object)
        dp = np.empty((len(self.sources), len(P), 3))
        for k, frame2base in enumerate(frames):
            base2frame = invert(frame2base)
            r = np.einsum("mij,mj->mi", base2frame[:, :3, :3], p_base) + base2frame[:, :3, 3]
            frame2camera = (base2camera @ frame2base)[:, :3, :3]
            sign = 1.0 if k < n_obj else -1.0  # camera-side errors enter inverted
            for c in range(6):
                dp[6 * k + c] = sign * np.einsum("mij,mj->mi", frame2camera, generator_action(c, r))
        d = self._d_nominal
        dq = -dp[..., 0] / d[0]
        dy = dp[..., 1] + dq * d[1]
        dz = dp[..., 2] + dq * d[2]
        gy, gz = self.camera.project_gradient(y_c, z_c)
        jx = -dq * d[0]
        jy = gy * dy + gz * dz
        return np.stack([jx.T, jy.T])
