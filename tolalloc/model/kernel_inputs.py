"""The inputs of the numba kernels (:mod:`tolalloc.model.kernels`) as named bundles.

Named tuples, which numba compiles as records with typed fields: a kernel reads
``chain.n_object`` rather than its fifth positional argument. This module
imports no numba, so building the bundles costs nothing at import.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

#: A crossing with ``|s| <= SERIES_BOUND`` (``s`` maps the travel onto [-1, 1]) may stop
#: by the kernel's curvature bound (:func:`tolalloc.model.kernels.series_and_curvature`),
#: which holds over ``|s| <= SERIES_BOUND + S_MARGIN``; one beyond stops only on a step
#: below tolerance.
SERIES_BOUND = 1.01
S_MARGIN = 0.01


class ChainFrames(NamedTuple):
    """The chain as the kernels compose it.

    Attributes
    ----------
    offsets : ndarray, shape (J + 1, 3)
        Joint offsets, mm, joint by joint, then a row of zeros.
    n_object : int
        Joints in the object branch (the first ``n_object`` rows of ``offsets``).
    rail : int
        Index of the prismatic joint.
    """

    offsets: np.ndarray
    n_object: int
    rail: int


class Imaging(NamedTuple):
    """The field points, the camera and the ideal image the errors are taken from.

    Attributes
    ----------
    px, py : ndarray, shape (m,)
        Object points, mm, on the object's z = 0 plane.
    focal_length_mm : float
    k1 : float
        Radial distortion, ``y = f u (1 + k1 u^2)``.
    x_ideal, y_ideal : ndarray, shape (m,)
        Image of the error-free machine: x in object mm, y in image-plane mm.
    d_nominal : float
        Camera x per mm of rail travel on the error-free machine.
    x_origin : float
        Camera x of the object origin at rail position 0 (where image x = object x).
    """

    px: np.ndarray
    py: np.ndarray
    focal_length_mm: float
    k1: float
    x_ideal: np.ndarray
    y_ideal: np.ndarray
    d_nominal: float
    x_origin: float


class PackedRail(NamedTuple):
    """The rail's running errors of ``n`` machines as flat arrays, ``P`` parts.

    Built by :meth:`tolalloc.model.profiles.RailProfiles.packed`.

    Attributes
    ----------
    constant : ndarray, shape (n, 6)
        Per machine, the profiles' constants (mm, rad); the kernel adds the rail
        joint's own entries of each error vector to them.
    kinds : ndarray of int64, shape (P,)
        0 power series in ``s``, 1 ``amplitude sin(wavenumber q + phase)``, 2 table.
    components : ndarray of int64, shape (P,)
        The error each part adds to: delta x, y, z, eps x, y, z as 0 ... 5.
    coef_start, coef_len : ndarray of int64, shape (P,)
        Each part's columns of ``coef`` (a series' coefficients, constant term
        first; a periodic part's amplitude and phase; none for a table).
    wavenumber : ndarray, shape (P,)
        ``2 pi / period`` in rad/mm for periodic parts, 0 otherwise.
    coef : ndarray, shape (C, n)
        Per-machine coefficients of all parts, a column per machine.
    table_x, table_y : ndarray, shape (T,)
        All tables' rail positions (mm) and values, concatenated.
    table_start, table_len : ndarray of int64, shape (P,)
        Each part's slice of ``table_x`` and ``table_y``.
    s_scale, s_offset : float
        ``s = s_scale q + s_offset`` maps the travel onto [-1, 1].
    poly_degree : ndarray of int64, shape (6,)
        Each component's degree in its merged power series (the sum of its series
        parts, see :func:`tolalloc.model.kernels.series_and_curvature`), -1 where it
        has no series.
    """

    constant: np.ndarray
    kinds: np.ndarray
    components: np.ndarray
    coef_start: np.ndarray
    coef_len: np.ndarray
    wavenumber: np.ndarray
    coef: np.ndarray
    table_x: np.ndarray
    table_y: np.ndarray
    table_start: np.ndarray
    table_len: np.ndarray
    s_scale: float
    s_offset: float
    poly_degree: np.ndarray
