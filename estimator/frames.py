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
* shank, for the ankle (``ANKLE_SHANK``): x = ankle axis (shank frame), z as above, axis master.
  The ankle is measured by ISB from the tibia's intermalleolar axis and the knee by Grood–Suntay from
  its plateau; the two axes differ (tibial torsion; a knee axis that takes up the gait's coupled
  adduction and rotation), and the ankle's proximal frame turns dorsiflexion into inversion and
  rotation in proportion to its error. Without an ankle axis (ankle hinge off) the knee's is used.
* foot: no standing pose is needed: the foot frame is the ankle's shank frame carried by the *mean*
  relative shank→foot orientation while the foot moves (:func:`foot_frame`), so the ankle angles are
  measured from the mean foot pose of the gait (offsets are removed; relative angles keep their axes).

Angles: :func:`kinestream.conventions.all_joint_angles_deg` (conventions.md signs and names).
"""

from __future__ import annotations

import numpy as np

from kinestream.conventions import all_joint_angles_deg

#: Side -> key of the shank frame the ankle angles use (x from the ankle axis), next to the segment
#: frames in an M dict.
ANKLE_SHANK: dict[str, str] = {s: f"shank_{s}@ankle" for s in ("r", "l")}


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


#: The foot frame's mean pose is taken over the samples where the foot IMU turns faster than this,
#: rad/s (walking: about 90 % of the gait cycle), when at least :data:`FOOT_MOVING_MIN_FRACTION` of
#: the span does; otherwise over all samples.
FOOT_MOVING_RATE_RAD_S = 1.0
FOOT_MOVING_MIN_FRACTION = 0.1


def foot_frame(R_shank: np.ndarray, M_shank: np.ndarray, R_foot: np.ndarray, dt_s: float) -> np.ndarray:
    """Foot M: the shank anatomical frame carried into the foot IMU at the mean relative pose of the
    samples where the foot moves.

    ``R_shank``, ``R_foot``: (N, 3, 3) IMU→nav at sample spacing ``dt_s`` (s); ``M_shank``: the
    ankle's shank frame. Standing and sitting are left out of the mean because how much of a span
    they fill changes its mean ankle pose: over all samples, a simulated 10-minute home walk's
    dorsiflexion zero moved by 2° between the 30 s windows with and without a sit.
    """
    rel = np.swapaxes(R_foot, 1, 2) @ R_shank
    step = np.einsum("nji,nji->n", R_foot[:-1], R_foot[1:])  # trace(R_n^T R_n+1) = 1 + 2 cos(angle)
    rate = np.arccos(np.clip((step - 1.0) / 2.0, -1.0, 1.0)) / dt_s
    moving = np.append(rate, rate[-1:]) > FOOT_MOVING_RATE_RAD_S  # the last sample: its last interval's
    if moving.mean() >= FOOT_MOVING_MIN_FRACTION:
        rel = rel[moving]
    return mean_rotation(rel) @ M_shank


def knee_axes_right(R: dict[str, np.ndarray], axes: dict[str, np.ndarray], pelvis_up) -> np.ndarray:
    """Pelvis right direction in the pelvis IMU frame from both knee axes (which point right).

    ``R``: segment -> (N, 3, 3) IMU -> nav orientations; ``axes``: unit axes in IMU frames (uses
    ``knee_{r,l}@thigh_{r,l}``); ``pelvis_up``: up in the pelvis IMU frame. The mean over the span,
    made horizontal (⟂ up): robust when the hips move in every DOF, and needs no hip axis.
    """
    k = sum(np.einsum("nji,njk,k->ni", R["pelvis"], R[f"thigh_{s}"], axes[f"knee_{s}@thigh_{s}"])
            for s in ("r", "l")).mean(axis=0)
    up = np.asarray(pelvis_up, float)
    k = k - (k @ up) * up
    return k / np.linalg.norm(k)


def static_frames(vectors: dict[str, np.ndarray], axes: dict[str, np.ndarray], pelvis_up: np.ndarray,
                  pelvis_right: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """M of pelvis, thighs and shanks, and the ankles' shank frames (:data:`ANKLE_SHANK`, where the
    ankle axes exist), from vectors and axes (foot frames need orientations).

    ``pelvis_right``: optional right direction in the pelvis IMU frame to use instead of the
    hip-centre line (when the hips were not excited enough to place the hip centres).
    """
    right = (np.asarray(vectors["pelvis>hip_r"]) - np.asarray(vectors["pelvis>hip_l"])
             if pelvis_right is None else pelvis_right)
    M = {"pelvis": frame_axis_master(right, pelvis_up)}
    for s in ("r", "l"):
        M[f"thigh_{s}"] = frame_axis_master(axes[f"knee_{s}@thigh_{s}"],
                                            vectors[f"thigh_{s}>hip_{s}"] - vectors[f"thigh_{s}>knee_{s}"])
        long_axis = vectors[f"shank_{s}>knee_{s}"] - vectors[f"shank_{s}>ankle_{s}"]
        knee = np.asarray(axes[f"knee_{s}@shank_{s}"], float)
        M[f"shank_{s}"] = frame_axis_master(knee, long_axis)
        ankle = axes.get(f"ankle_{s}@shank_{s}")
        if ankle is not None:
            ankle = np.asarray(ankle, float)
            M[ANKLE_SHANK[s]] = frame_axis_master(ankle if ankle @ knee >= 0 else -ankle, long_axis)
    return M


def ankle_shank(M: dict[str, np.ndarray], side: str) -> np.ndarray:
    """The shank frame of the ankle on ``side``: :data:`ANKLE_SHANK` if present, else the shank's."""
    return M.get(ANKLE_SHANK[side], M[f"shank_{side}"])


def segment_frames(R_imu: dict[str, np.ndarray], M: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Anatomical frames in nav, segment -> (N, 3, 3) = R_imu · M."""
    return {seg: R_imu[seg] @ M[seg] for seg in M if seg in R_imu}


def joint_angles_deg(R_imu: dict[str, np.ndarray], M: dict[str, np.ndarray]) -> np.ndarray:
    """(N, 18) joint angles, degrees, conventions.md order and signs; the ankles from their shank
    frames (:data:`ANKLE_SHANK`) where ``M`` has them."""
    ankle = {f"ankle_{s}": R_imu[f"shank_{s}"] @ M[k] for s, k in ANKLE_SHANK.items()
             if k in M and f"shank_{s}" in R_imu}
    return all_joint_angles_deg(segment_frames(R_imu, M), proximal=ankle)
