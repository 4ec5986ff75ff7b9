"""Relative-heading alignment of the initialisation (estimator/init.py, step 1): a known heading
error of the distal IMU, constant or drifting, is recovered; with ``drift=False`` it is held
constant."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinestream.conventions import GRAVITY
from kinestream.estimator import init

RATE = 100.0
AXIS = np.array([0.1, 0.2, 0.97]) / np.linalg.norm([0.1, 0.2, 0.97])  # joint axis, proximal frame
S_P = np.array([0.05, -0.02, -0.30])  # proximal IMU -> joint centre, proximal IMU frame (m)
S_D = np.array([-0.04, 0.03, 0.20])  # distal IMU -> joint centre, distal IMU frame (m)


def _poses(t):
    """Proximal and distal IMU orientation (IMU→nav) and position at times t (s)."""
    ang = np.stack([0.5 * np.sin(1.3 * t), 0.4 * np.sin(0.9 * t + 1.0), 0.9 * np.sin(0.5 * t)], -1)
    R_p = Rotation.from_euler("xyz", ang).as_matrix()
    p_p = np.stack([0.3 * np.sin(0.7 * t), 0.2 * np.sin(1.1 * t), 1.0 + 0.05 * np.sin(2.0 * t)], -1)
    R_d = R_p @ Rotation.from_rotvec((0.8 + 0.7 * np.sin(2.2 * t))[:, None] * AXIS).as_matrix()
    centre = p_p + np.einsum("nij,j->ni", R_p, S_P)
    return (R_p, p_p), (R_d, centre - np.einsum("nij,j->ni", R_d, S_D))


def _signals(t, which, h=1e-4):
    (Rm, pm), (R0, p0), (Rp, pp) = (_poses(t + d)[which] for d in (-h, 0.0, h))
    gyr = Rotation.from_matrix(np.swapaxes(Rm, 1, 2) @ Rp).as_rotvec() / (2 * h)
    f = np.einsum("nji,nj->ni", R0, (pp - 2 * p0 + pm) / h ** 2 + np.array([0.0, 0.0, GRAVITY]))
    return R0, f, gyr


def _perp(v):
    """The part of v orthogonal to the joint axis (the same vector in both IMU frames)."""
    return v - (v @ AXIS) * AXIS


@pytest.fixture(scope="module")
def pair():
    t = np.arange(int(20 * RATE)) / RATE
    return t, _signals(t, 0), _signals(t, 1)


@pytest.mark.parametrize("drift_deg_s", [0.0, 2.0])
def test_heading_error_of_the_distal_imu_is_recovered(pair, drift_deg_s):
    t, (R_p, f_p, w_p), (R_d, f_d, w_d) = pair
    err = np.radians(25.0 + drift_deg_s * t)  # heading error of the distal "fused" orientation
    prox = init._signals(t, R_p, f_p, w_p, RATE, 2)
    dist = init._signals(t, init.rot_z(err) @ R_d, f_d, w_d, RATE, 2)
    ji = init.init_joint(prox, dist)
    assert np.degrees(ji.psi0_rad) == pytest.approx(-25.0, abs=0.5)
    assert np.degrees(ji.psi_rate_rad_s) == pytest.approx(-drift_deg_s, abs=0.05)
    # vectors: the component along the hinge axis is not observable (the fit's pull picks the point
    # nearest the sensors); the rest is
    np.testing.assert_allclose(_perp(ji.s_prox), _perp(S_P), atol=0.01)
    np.testing.assert_allclose(_perp(ji.s_dist), _perp(S_D), atol=0.01)
    held = init.init_joint(prox, dist, drift=False)
    assert held.psi_rate_rad_s == 0.0
    if drift_deg_s == 0.0:
        assert np.degrees(held.psi0_rad) == pytest.approx(-25.0, abs=0.5)
        np.testing.assert_allclose(_perp(held.s_prox), _perp(S_P), atol=0.01)
    else:  # a real drift is not absorbed: the fit is clearly worse without it
        assert held.rms_m_s2 > 3.0 * ji.rms_m_s2
