"""Small synthetic IMU signals with exact truth for the fusion tests (sensor → nav quaternions, z up)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

G = 9.81


def from_rotation(rot: Rotation) -> np.ndarray:
    """scipy Rotation → (N, 4) scalar-first quaternions."""
    return rot.as_quat(scalar_first=True)


def to_rotation(q_wxyz: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.asarray(q_wxyz), scalar_first=True)


def synth(t_s: np.ndarray, omega_body, R0: Rotation, bias=(0.0, 0.0, 0.0), acc_nav=None,
          gyr_noise: float = 0.0, acc_noise: float = 0.0, seed: int = 0, substeps: int = 20):
    """IMU readings for a body rotating at ``omega_body(t) -> (3,) rad/s`` (body frame) from ``R0``.

    Truth is integrated with ``substeps`` closed-form steps per sample interval; the gyro reading at
    sample k is the mean body rate over the interval ending at t_k (what an integrating gyro reports).
    ``acc_nav(t) -> (3,)`` is the linear acceleration in nav (m/s²), zero when None.

    Returns: (acc (N, 3) m/s², gyr (N, 3) rad/s, q_true (N, 4)).
    """
    rng = np.random.default_rng(seed)
    n = len(t_s)
    R = R0
    rots = [R]
    gyr = np.zeros((n, 3))
    gyr[0] = omega_body(t_s[0])
    for k in range(1, n):
        dt = (t_s[k] - t_s[k - 1]) / substeps
        acc_w = np.zeros(3)
        for j in range(substeps):
            w = np.asarray(omega_body(t_s[k - 1] + (j + 0.5) * dt))
            R = R * Rotation.from_rotvec(w * dt)
            acc_w += w
        gyr[k] = acc_w / substeps
        rots.append(R)
    rot = Rotation.concatenate(rots)
    f_nav = np.tile([0.0, 0.0, G], (n, 1))
    if acc_nav is not None:
        f_nav = f_nav + np.array([acc_nav(t) for t in t_s])
    acc = rot.inv().apply(f_nav)
    gyr = gyr + np.asarray(bias) + rng.normal(0.0, gyr_noise, (n, 3))
    acc = acc + rng.normal(0.0, acc_noise, (n, 3))
    return acc, gyr, from_rotation(rot)


def inclination_deg(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Angle between estimated and true up direction in the sensor frame, degrees (per row)."""
    up_e = to_rotation(q_est).inv().apply([0.0, 0.0, 1.0])
    up_t = to_rotation(q_true).inv().apply([0.0, 0.0, 1.0])
    return np.degrees(np.arccos(np.clip(np.sum(np.atleast_2d(up_e) * np.atleast_2d(up_t), axis=1), -1, 1)))


def heading_deg(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Twist about nav z of R_est R_true^T, degrees (per row)."""
    d = (to_rotation(q_est) * to_rotation(q_true).inv()).as_quat(scalar_first=True)
    d = np.atleast_2d(d)
    return np.degrees(2.0 * np.arctan2(d[:, 3], d[:, 0]))
