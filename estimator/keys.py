"""GTSAM keys of the body model: one small helper per variable family.

Per-IMU, per-keyframe variables use ``gtsam.symbol(letter, segment_index * KF_STRIDE + k)``; static
variables (IMU→joint-centre vectors, hinge axes, per-window biases) get their own letters and an index
from the fixed name tables below, so a key printed by GTSAM names what it is.
"""

from __future__ import annotations

import gtsam

from kinestream.conventions import SEGMENTS

#: Keyframe indices per segment are offset by this stride (room for 10^7 keyframes per window).
KF_STRIDE = 10_000_000

#: The 12 static IMU→joint-centre vectors, each in its IMU frame: name -> (segment, joint key).
VECTORS: dict[str, tuple[str, str]] = {
    "pelvis>hip_r": ("pelvis", "hip_r"),
    "pelvis>hip_l": ("pelvis", "hip_l"),
    "thigh_r>hip_r": ("thigh_r", "hip_r"),
    "thigh_r>knee_r": ("thigh_r", "knee_r"),
    "shank_r>knee_r": ("shank_r", "knee_r"),
    "shank_r>ankle_r": ("shank_r", "ankle_r"),
    "foot_r>ankle_r": ("foot_r", "ankle_r"),
    "thigh_l>hip_l": ("thigh_l", "hip_l"),
    "thigh_l>knee_l": ("thigh_l", "knee_l"),
    "shank_l>knee_l": ("shank_l", "knee_l"),
    "shank_l>ankle_l": ("shank_l", "ankle_l"),
    "foot_l>ankle_l": ("foot_l", "ankle_l"),
}

#: The 11 unit hinge axes, each in an IMU frame: name -> (segment, joint key). One pelvis axis is
#: shared by both hips (the paper's loose hip hinge); every axis points to the subject's right.
AXES: dict[str, tuple[str, str]] = {
    "hip@pelvis": ("pelvis", "hip"),
    "hip_r@thigh_r": ("thigh_r", "hip_r"),
    "hip_l@thigh_l": ("thigh_l", "hip_l"),
    "knee_r@thigh_r": ("thigh_r", "knee_r"),
    "knee_r@shank_r": ("shank_r", "knee_r"),
    "knee_l@thigh_l": ("thigh_l", "knee_l"),
    "knee_l@shank_l": ("shank_l", "knee_l"),
    "ankle_r@shank_r": ("shank_r", "ankle_r"),
    "ankle_r@foot_r": ("foot_r", "ankle_r"),
    "ankle_l@shank_l": ("shank_l", "ankle_l"),
    "ankle_l@foot_l": ("foot_l", "ankle_l"),
}

_VEC_NAMES = tuple(VECTORS)
_AXIS_NAMES = tuple(AXES)


def _seg_index(segment: str) -> int:
    return SEGMENTS.index(segment)


def pose(segment: str, k: int) -> int:
    """Key of the IMU pose (Pose3, IMU→nav) of ``segment`` at keyframe ``k``."""
    return gtsam.symbol("x", _seg_index(segment) * KF_STRIDE + k)


def vel(segment: str, k: int) -> int:
    """Key of the IMU velocity (Vector3, nav frame, m/s) at keyframe ``k``."""
    return gtsam.symbol("v", _seg_index(segment) * KF_STRIDE + k)


def angvel(segment: str, k: int) -> int:
    """Key of the bias-free angular velocity (Vector3, IMU frame, rad/s) at keyframe ``k``."""
    return gtsam.symbol("w", _seg_index(segment) * KF_STRIDE + k)


def bias(segment: str, k: int = 0) -> int:
    """Key of the IMU bias (imuBias.ConstantBias: accel m/s², gyro rad/s); ``k`` = 0 when static."""
    return gtsam.symbol("b", _seg_index(segment) * KF_STRIDE + k)


def vector(name: str) -> int:
    """Key of a static IMU→joint-centre vector (Point3, IMU frame, m), name from :data:`VECTORS`."""
    return gtsam.symbol("s", _VEC_NAMES.index(name))


def axis(name: str) -> int:
    """Key of a static hinge axis (Unit3, IMU frame), name from :data:`AXES`."""
    return gtsam.symbol("k", _AXIS_NAMES.index(name))


def leg_vectors(side: str) -> dict[str, str]:
    """Vector names of one leg by role: hip_p (pelvis), hip, knee_t, knee_s, ankle_s, ankle_f."""
    return {
        "hip_p": f"pelvis>hip_{side}",
        "hip": f"thigh_{side}>hip_{side}",
        "knee_t": f"thigh_{side}>knee_{side}",
        "knee_s": f"shank_{side}>knee_{side}",
        "ankle_s": f"shank_{side}>ankle_{side}",
        "ankle_f": f"foot_{side}>ankle_{side}",
    }


def joint_vectors(joint: str, side: str) -> tuple[str, str]:
    """(proximal, distal) vector names of one joint (``hip``/``knee``/``ankle``) and side."""
    v = leg_vectors(side)
    return {"hip": (v["hip_p"], v["hip"]), "knee": (v["knee_t"], v["knee_s"]),
            "ankle": (v["ankle_s"], v["ankle_f"])}[joint]


def joint_axes(joint: str, side: str) -> tuple[str, str]:
    """(proximal-frame, distal-frame) axis names of one joint and side."""
    if joint == "hip":
        return "hip@pelvis", f"hip_{side}@thigh_{side}"
    if joint == "knee":
        return f"knee_{side}@thigh_{side}", f"knee_{side}@shank_{side}"
    return f"ankle_{side}@shank_{side}", f"ankle_{side}@foot_{side}"
