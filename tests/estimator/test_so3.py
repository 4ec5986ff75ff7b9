"""Batched rotation helpers against scipy's rotation objects."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from kinestream.estimator import so3


def test_euler_xyz_matches_scipy_on_random_and_near_limit_rotations():
    R = Rotation.random(500, random_state=1).as_matrix()
    # near b = ±90 deg, where an arcsin-based formula loses precision
    near = Rotation.from_euler("XYZ", [[0.3, np.pi / 2 - 1e-5, -0.7], [-2.0, -np.pi / 2 + 1e-4, 1.1]])
    R = np.concatenate([R, near.as_matrix()])
    np.testing.assert_allclose(so3.euler_xyz(R), Rotation.from_matrix(R).as_euler("XYZ"), atol=1e-9)
    # batch shape is kept
    assert so3.euler_xyz(R[:12].reshape(3, 4, 3, 3)).shape == (3, 4, 3)


def test_exp_matches_scipy_including_tiny_and_large_angles():
    rng = np.random.default_rng(2)
    v = np.concatenate([rng.normal(size=(200, 3)), 1e-9 * rng.normal(size=(5, 3)), np.zeros((1, 3)),
                        [[np.pi - 1e-7, 0.0, 0.0]]])
    np.testing.assert_allclose(so3.exp(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-12)


def test_slerp_matches_scipy_per_column():
    Ra = Rotation.random(7, random_state=3).as_matrix()
    Rb = Rotation.random(7, random_state=4).as_matrix()
    f = np.linspace(0.0, 1.0, 21)
    out = so3.slerp(Ra, Rb, f)
    assert out.shape == (21, 7, 3, 3)
    for s in range(7):
        ref = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([Ra[s], Rb[s]])))(f).as_matrix()
        np.testing.assert_allclose(out[:, s], ref, atol=1e-12)
