from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from tolalloc.model.transforms import error_transform, invert, rotate_xyz, rotation_xyz, translation


def test_rotation_matches_scipy_extrinsic_xyz():
    angles = np.random.default_rng(0).uniform(-3, 3, size=(500, 3))
    np.testing.assert_allclose(
        rotation_xyz(angles), Rotation.from_euler("xyz", angles).as_matrix(), atol=1e-14
    )


def test_invert_is_the_inverse():
    rng = np.random.default_rng(1)
    E = error_transform(np.column_stack([rng.normal(size=(50, 3)), rng.uniform(-1, 1, (50, 3))]))
    T = translation(rng.normal(size=(50, 3))) @ E
    np.testing.assert_allclose(invert(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-13)


def test_rotate_by_components_matches_matrices():
    rng = np.random.default_rng(2)
    angles = rng.uniform(-1, 1, size=(40, 3))
    v = rng.normal(size=(40, 3))
    R = rotation_xyz(angles)
    for inverse, M in ((False, R), (True, np.swapaxes(R, 1, 2))):
        got = np.stack(rotate_xyz(angles.T, *v.T, inverse=inverse), axis=-1)
        np.testing.assert_allclose(got, np.einsum("nij,nj->ni", M, v), atol=1e-14)
