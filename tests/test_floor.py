"""The sensor-floor diagnosis: zero for gyros consistent with the truth, and it measures a known
sensor wobble on the segment."""

import numpy as np
from scipy.spatial.transform import Rotation

from kinestream.bench.floor import floor_residuals_deg, integrate_gyro
from kinestream.conventions import JOINTS, joint_rotation

KNEE_R = next(j for j in JOINTS if j.key == "knee_r")
DT = 0.005


def _body_rates(R: np.ndarray) -> np.ndarray:
    """Body rates whose mean-of-ends integration reproduces R (central differences, end held)."""
    step = Rotation.from_matrix(np.swapaxes(R[:-1], 1, 2) @ R[1:]).as_rotvec() / DT
    w = np.empty((len(R), 3))
    w[0] = step[0]
    for i in range(len(step)):  # mean of ends = step  =>  w[i + 1] = 2 step[i] - w[i]
        w[i + 1] = 2 * step[i] - w[i]
    return w


def _knee(n=1200, wobble_deg=0.0):
    """Consistent thigh/shank IMU orientations for a swinging knee; the shank IMU optionally wobbles
    about the shank's flexion axis by ``wobble_deg`` at 7 Hz (a soft-tissue-like motion the truth
    does not have)."""
    rng = np.random.default_rng(4)
    t = np.arange(n) * DT
    true_deg = np.column_stack([30 + 25 * np.sin(2 * np.pi * 0.9 * t), 2 * np.sin(2 * np.pi * 0.9 * t + 1),
                                3 * np.sin(2 * np.pi * 1.8 * t)])
    M_p, M_d = Rotation.random(2, random_state=rng).as_matrix()
    swing = np.column_stack([0.3 * np.sin(2 * np.pi * 0.9 * t), 0.2 * t])
    R_thigh_anat = Rotation.from_euler("xz", swing).as_matrix()
    R_p = R_thigh_anat @ M_p.T
    R_d = R_thigh_anat @ joint_rotation(np.radians(true_deg), KNEE_R) @ M_d.T
    wobble = np.radians(wobble_deg) * np.sin(2 * np.pi * 7.0 * t)
    wob = Rotation.from_rotvec(wobble[:, None] * M_d[:, 0]).as_matrix()
    return true_deg, M_p, M_d, R_p, _body_rates(R_p), _body_rates(R_d @ wob)


def test_integrate_gyro_reproduces_the_orientations():
    _, _, _, R_p, w_p, _ = _knee()
    np.testing.assert_allclose(integrate_gyro(w_p, DT), np.swapaxes(R_p[0], 0, 1) @ R_p, atol=1e-6)


def test_consistent_gyros_have_no_floor():
    true_deg, M_p, M_d, _, w_p, w_d = _knee()
    e = floor_residuals_deg(integrate_gyro(w_p, DT), integrate_gyro(w_d, DT), M_p, M_d, true_deg, KNEE_R, 220)
    assert e.shape == (5 * 220, 3)
    assert np.abs(e).max() < 1e-3


def test_a_sensor_wobble_about_the_hinge_axis_is_the_floor_of_flexion():
    true_deg, M_p, M_d, _, w_p, w_d = _knee(wobble_deg=1.0)
    e = floor_residuals_deg(integrate_gyro(w_p, DT), integrate_gyro(w_d, DT), M_p, M_d, true_deg, KNEE_R, 220)
    sd = e.std(axis=0)
    assert abs(sd[0] - 1.0 / np.sqrt(2)) < 0.08  # a 1 deg sine, about the flexion axis
    assert sd[1] < 0.1 and sd[2] < 0.1
