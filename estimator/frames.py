"""Anatomical segment frames from the estimated static variables, and the 18 joint angles.

Each segment's anatomical frame is a constant rotation ``M_X`` of its IMU frame (columns = anatomical
x, y, z axes written in IMU coordinates), so the anatomical frame in nav is ``R_X M_X``.

* pelvis (paper Eq. 1–2): x toward the right hip centre, ``(s_rh − s_lh)/‖·‖`` (master); z from the
  mean gravity direction (specific force) in the pelvis IMU, made orthogonal to x; y = z × x.
* thigh: x = knee axis (thigh frame, pointing right), z = hip centre − knee centre, y = z × x,
  z re-orthogonalised (axis master: the flexion axis is kept exactly).
* shank: x = knee axis (shank frame), z = knee centre − ankle centre, axis master.
  For a knee that does not move like a hinge the knee axis is poorly determined and the long axis
  (joint centres, identified from accelerations) is kept exactly instead (:func:`frame_long_axis_master`).
* foot: no standing pose is needed: the foot frame is the shank frame carried by the *mean* relative
  shank→foot orientation of the recording, so the ankle angles are measured from the mean foot pose
  (offsets are removed; relative angles keep their axes).

Angles: :func:`kinestream.conventions.all_joint_angles_deg` (conventions.md signs and names).
"""

from __future__ import annotations

import numpy as np

from kinestream.conventions import all_joint_angles_deg


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def frame_axis_master(x_axis, z_dir) -> np.ndarray:
    """M (3×3, columns x, y, z in IMU coordinates) with x exact and z the closest direction ⟂ x."""
    x = _unit(x_axis)
    y = _unit(np.cross(_unit(z_dir), x))
    z = np.cross(x, y)
    return np.column_stack([x, y, z])


def frame_long_axis_master(x_dir, z_axis) -> np.ndarray:
    """M (3×3, columns x, y, z in IMU coordinates) with z exact and x the closest direction ⟂ z."""
    z = _unit(z_axis)
    y = _unit(np.cross(z, _unit(x_dir)))
    return np.column_stack([np.cross(y, z), y, z])


def pelvis_frame(s_hip_r, s_hip_l, up) -> np.ndarray:
    """Pelvis M from the hip-centre vectors and the up direction in the pelvis IMU (Eq. 1–2)."""
    return frame_axis_master(np.asarray(s_hip_r) - np.asarray(s_hip_l), up)


def mean_rotation(Rs: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of rotations (N, 3, 3): projection of the arithmetic mean onto SO(3)."""
    U, _, Vt = np.linalg.svd(np.mean(Rs, axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def mean_up(acc_m_s2: np.ndarray) -> np.ndarray:
    """Mean gravity-up direction in the IMU frame: the mean of the normalised specific force."""
    a = np.asarray(acc_m_s2, dtype=float)
    n = np.linalg.norm(a, axis=1, keepdims=True)
    ok = n[:, 0] > 1e-6
    return _unit(np.mean(a[ok] / n[ok], axis=0))


def foot_frame(R_shank: np.ndarray, M_shank: np.ndarray, R_foot: np.ndarray) -> np.ndarray:
    """Foot M: the shank anatomical frame carried into the foot IMU at the mean relative pose."""
    rel = np.swapaxes(R_foot, 1, 2) @ R_shank
    return mean_rotation(rel) @ M_shank


def static_frames(vectors: dict[str, np.ndarray], axes: dict[str, np.ndarray], pelvis_up: np.ndarray,
                  pelvis_right: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """M of pelvis, thighs and shanks from vectors and axes (foot frames need orientations).

    ``pelvis_right``: optional right direction in the pelvis IMU frame to use instead of the
    hip-centre line (when the hips were not excited enough to place the hip centres).
    """
    right = (np.asarray(vectors["pelvis>hip_r"]) - np.asarray(vectors["pelvis>hip_l"])
             if pelvis_right is None else pelvis_right)
    M = {"pelvis": frame_axis_master(right, pelvis_up)}
    for s in ("r", "l"):
        M[f"thigh_{s}"] = frame_axis_master(axes[f"knee_{s}@thigh_{s}"],
                                            vectors[f"thigh_{s}>hip_{s}"] - vectors[f"thigh_{s}>knee_{s}"])
        M[f"shank_{s}"] = frame_axis_master(axes[f"knee_{s}@shank_{s}"],
                                            vectors[f"shank_{s}>knee_{s}"] - vectors[f"shank_{s}>ankle_{s}"])
    return M


def segment_frames(R_imu: dict[str, np.ndarray], M: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Anatomical frames in nav, segment -> (N, 3, 3) = R_imu · M."""
    return {seg: R_imu[seg] @ M[seg] for seg in M if seg in R_imu}


def joint_angles_deg(R_imu: dict[str, np.ndarray], M: dict[str, np.ndarray]) -> np.ndarray:
    """(N, 18) joint angles, degrees, conventions.md order and signs."""
    return all_joint_angles_deg(segment_frames(R_imu, M))
