"""Names, signs and the joint-angle formula of ``conventions.md``, in one place.

Everything that writes or reads angles (simulator truth, estimator, CSV files, Zenoh payloads,
evaluation) goes through this module, so the sign conventions exist exactly once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

#: Standard gravity magnitude, m/s². Nav frame gravity is (0, 0, -GRAVITY).
GRAVITY = 9.81
GRAVITY_NAV = np.array([0.0, 0.0, -GRAVITY])

#: The seven IMUs, named by segment.
SEGMENTS: tuple[str, ...] = ("pelvis", "thigh_r", "thigh_l", "shank_r", "shank_l", "foot_r", "foot_l")
SIDES: tuple[str, ...] = ("r", "l")


@dataclass(frozen=True)
class Joint:
    """A joint between a proximal and a distal segment on one side."""

    name: str  #: "hip", "knee" or "ankle"
    side: str  #: "r" or "l"
    proximal: str  #: proximal segment name
    distal: str  #: distal segment name

    @property
    def key(self) -> str:
        """Joint identifier as used in columns and topics, e.g. ``knee_r``."""
        return f"{self.name}_{self.side}"


def _leg_joints(side: str) -> tuple[Joint, ...]:
    return (
        Joint("hip", side, "pelvis", f"thigh_{side}"),
        Joint("knee", side, f"thigh_{side}", f"shank_{side}"),
        Joint("ankle", side, f"shank_{side}", f"foot_{side}"),
    )


#: The six joints, right leg first (hip, knee, ankle), then left.
JOINTS: tuple[Joint, ...] = _leg_joints("r") + _leg_joints("l")

#: DOF names per joint, in the order (a, b, c) of the intrinsic X-Y-Z decomposition.
DOF_NAMES: dict[str, tuple[str, str, str]] = {
    "hip": ("flexion", "adduction", "rotation"),
    "knee": ("flexion", "adduction", "rotation"),
    "ankle": ("dorsiflexion", "inversion", "rotation"),
}

#: Sign applied to (a, b, c) per joint name and side to obtain the clinical angle.
_SIGNS: dict[tuple[str, str], tuple[float, float, float]] = {
    ("hip", "r"): (1.0, 1.0, 1.0),
    ("hip", "l"): (1.0, -1.0, -1.0),
    ("knee", "r"): (-1.0, 1.0, 1.0),
    ("knee", "l"): (-1.0, -1.0, -1.0),
    ("ankle", "r"): (1.0, 1.0, 1.0),
    ("ankle", "l"): (1.0, -1.0, -1.0),
}

#: The 18 angle column names (degrees), right side then left, in conventions.md order.
ANGLE_COLUMNS: tuple[str, ...] = tuple(
    f"{j.name}_{dof}_{j.side}" for j in JOINTS for dof in DOF_NAMES[j.name]
)
#: Header of every angle table: time first, then the 18 angles.
TABLE_COLUMNS: tuple[str, ...] = ("time_s",) + ANGLE_COLUMNS


def angle_columns(joint: Joint) -> tuple[str, str, str]:
    """The three column names of one joint, e.g. ``('knee_flexion_r', ...)``."""
    return tuple(f"{joint.name}_{dof}_{joint.side}" for dof in DOF_NAMES[joint.name])


def joint_slice(joint: Joint) -> slice:
    """Index range of a joint's three DOFs inside :data:`ANGLE_COLUMNS`."""
    i = JOINTS.index(joint) * 3
    return slice(i, i + 3)


def segment_columns(segment: str) -> np.ndarray:
    """Indices in :data:`ANGLE_COLUMNS` of the angles of the joints ``segment`` belongs to."""
    return np.array([c for joint in JOINTS if segment in (joint.proximal, joint.distal)
                     for c in range(joint_slice(joint).start, joint_slice(joint).stop)], dtype=int)


def joint_angles_rad(R_prox: np.ndarray, R_dist: np.ndarray, joint: Joint) -> np.ndarray:
    """Clinical angles of one joint, radians, signs of conventions.md.

    Args:
        R_prox: (3, 3) or (N, 3, 3) anatomical frame of the proximal segment -> nav.
        R_dist: same shape, anatomical frame of the distal segment -> nav.
        joint: which joint (selects the sign convention).

    Returns:
        (3,) or (N, 3): (flexion-like, adduction-like, rotation) for that joint and side.
    """
    R_prox = np.asarray(R_prox, dtype=float)
    R_dist = np.asarray(R_dist, dtype=float)
    rel = np.swapaxes(R_prox, -1, -2) @ R_dist
    abc = Rotation.from_matrix(rel.reshape(-1, 3, 3)).as_euler("XYZ")
    abc = abc * np.asarray(_SIGNS[(joint.name, joint.side)])
    return abc.reshape(rel.shape[:-2] + (3,))


def joint_rotation(angles_rad: np.ndarray, joint: Joint) -> np.ndarray:
    """Inverse of :func:`joint_angles_rad`: R_P^T R_D (…, 3, 3) from clinical angles (…, 3), radians."""
    a = np.asarray(angles_rad, dtype=float)
    abc = a * np.asarray(_SIGNS[(joint.name, joint.side)])
    R = Rotation.from_euler("XYZ", abc.reshape(-1, 3)).as_matrix()
    return R.reshape(a.shape[:-1] + (3, 3))


def all_joint_angles_deg(frames: dict[str, np.ndarray],
                         proximal: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """The 18 clinical angles, degrees, from anatomical segment frames.

    Args:
        frames: segment name -> (N, 3, 3) anatomical frame -> nav. Missing segments give NaN for
            every joint that uses them.
        proximal: optional joint key (e.g. ``ankle_r``) -> (N, 3, 3) proximal frame -> nav to use
            for that joint instead of ``frames[joint.proximal]``.

    Returns:
        (N, 18) degrees in :data:`ANGLE_COLUMNS` order.
    """
    n = len(next(iter(frames.values())))
    out = np.full((n, len(ANGLE_COLUMNS)), np.nan)
    proximal = proximal or {}
    for joint in JOINTS:
        prox = proximal.get(joint.key, frames.get(joint.proximal))
        if prox is not None and joint.distal in frames:
            out[:, joint_slice(joint)] = np.degrees(joint_angles_rad(prox, frames[joint.distal], joint))
    return out


def conventions_description() -> dict:
    """Machine-readable description of names, units, signs and frames (schema versioned)."""
    return {
        "schema": "kinestream-conventions/1",
        "segments": list(SEGMENTS),
        "angle_columns": list(TABLE_COLUMNS),
        "angle_units": "deg",
        "time": "output time base: pelvis IMU clock, s since its first sample",
        "nav_frame": "z up, gravity (0, 0, -9.81) m/s^2, arbitrary heading (no magnetometer)",
        "decomposition": "R = R_proximal^T R_distal = Rx(a) Ry(b) Rz(c) (intrinsic XYZ, Grood-Suntay)",
        "signs": {
            f"{name}_{side}": dict(zip(DOF_NAMES[name], signs, strict=True))
            for (name, side), signs in _SIGNS.items()
        },
        "positive": {
            "hip": ["flexion", "adduction", "internal rotation"],
            "knee": ["flexion", "adduction (varus)", "tibial internal rotation"],
            "ankle": ["dorsiflexion", "inversion", "internal rotation (toes in)"],
        },
        "segment_frames": {
            "pelvis": "origin mid hip centres; x to right hip centre, y anterior, z superior",
            "thigh": "origin hip centre; x right, y anterior, z knee->hip",
            "shank": "origin knee centre; x right, y anterior, z ankle->knee (x along the knee axis for "
                     "the knee angles, along the ankle axis for the ankle angles: ISB ankle, "
                     "Grood-Suntay knee)",
            "foot": "origin ankle centre; x right, y toward toes, z up at neutral",
        },
        "missing": "NaN (empty in CSV), never 0",
    }
