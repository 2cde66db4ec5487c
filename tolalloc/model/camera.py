"""The line-scan pinhole camera with radial distortion (paper eqs. 9-11).

The camera frame has its origin at the centre of the sensor line, the line along
y, and looks down -z: the pinhole sits at ``(0, 0, -f)``, so an object point at
``(y_c, z_c)`` with ``z_c < -f`` images at ``y_i = f u + k1 f u**3`` with
``u = y_c / (z_c + f)``. The view plane is the camera's ``x = 0`` plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LineScanCamera:
    """Camera constants.

    Attributes
    ----------
    focal_length_mm : float
    k1 : float
        Radial distortion coefficient (dimensionless, paper eq. 10).
    pixel_pitch_mm : float
        Sensor pixel size along the line: image-plane mm per y pixel.
    scan_pitch_mm : float
        Object travel per image line: object mm per x pixel.
    """

    focal_length_mm: float
    k1: float
    pixel_pitch_mm: float
    scan_pitch_mm: float

    def project(self, y_c, z_c):
        """Image-plane y (mm) of camera-frame points; arrays broadcast."""
        f = self.focal_length_mm
        u = y_c / (z_c + f)
        return f * u * (1.0 + self.k1 * u * u)

    def project_gradient(self, y_c, z_c):
        """Partial derivatives ``(d y_i / d y_c, d y_i / d z_c)`` of :meth:`project`."""
        f = self.focal_length_mm
        w = z_c + f
        u = y_c / w
        dyi_du = f * (1.0 + 3.0 * self.k1 * u * u)  # f * D(y), paper eq. 18
        return dyi_du / w, -dyi_du * u / w

    def to_pixels(self, err_x_mm, err_y_mm, out=None):
        """Image error in pixels: x per scan line, y per sensor pixel.

        Parameters
        ----------
        err_x_mm, err_y_mm : array_like
            x error in object mm, y error in image-plane mm; same shape.
        out : ndarray, shape (2, ...), optional
            Where to write the two (it may hold the inputs themselves: in place).

        Returns
        -------
        tuple of ndarray, or ``out``
            The x and y errors in pixels, the same numbers either way.
        """
        if out is None:
            return err_x_mm / self.scan_pitch_mm, err_y_mm / self.pixel_pitch_mm
        np.divide(err_x_mm, self.scan_pitch_mm, out=out[0])
        np.divide(err_y_mm, self.pixel_pitch_mm, out=out[1])
        return out
