from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from tolalloc.transforms import error_transform, invert, rotation_xyz, translation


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
