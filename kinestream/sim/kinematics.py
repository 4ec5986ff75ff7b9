"""Rigid-body kinematics of the seven-segment lower body, with exact derivatives.

Every motion channel (pelvis position and orientation angles, the 18 clinical joint angles, the
soft-tissue motion of each IMU) is a quintic spline of time (see :mod:`kinestream.sim.motion`), so
its first and second derivatives are exact. Orientations are products of elementary rotations;
:func:`compose` propagates orientation, body-frame angular velocity and body-frame angular
acceleration through a product, and positions are propagated down the chain
pelvis -> thigh -> shank -> foot with the rigid-body formula, so joint centres coincide and the
IMU specific force and angular rate are the exact derivatives of the generated motion.

Frames: nav z up, gravity (0, 0, -9.81) m/s²; orientations map body vectors to nav.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinestream.conventions import GRAVITY_NAV, JOINTS, Joint, joint_angles_rad

_AXES = np.eye(3)


@dataclass
class Motion3:
    """Orientation with its derivatives over N time steps.

    Attributes:
        R: (N, 3, 3) body -> nav.
        w: (N, 3) angular velocity of the body relative to nav, body frame, rad/s.
        a: (N, 3) time derivative of ``w`` (body-frame angular acceleration), rad/s².
    """

    R: np.ndarray
    w: np.ndarray
    a: np.ndarray


@dataclass
class SegmentKinematics:
    """Anatomical frame and origin of one segment over N time steps (nav frame, SI units).

    ``rot`` is the anatomical frame (origin at the proximal joint centre), ``p``/``v``/``acc`` the
    origin's position, velocity and acceleration in nav, m, m/s, m/s².
    """

    rot: Motion3
    p: np.ndarray
    v: np.ndarray
    acc: np.ndarray


def rot_axis(axis: int, angle: np.ndarray) -> np.ndarray:
    """(N, 3, 3) elementary rotation about body axis 0/1/2 by ``angle`` (N,) rad."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def elementary(axis: int, angle: np.ndarray, rate: np.ndarray, accel: np.ndarray) -> Motion3:
    """Rotation about a fixed body axis with angle (rad), its rate (rad/s) and acceleration (rad/s²)."""
    e = _AXES[axis]
    return Motion3(rot_axis(axis, angle), rate[:, None] * e, accel[:, None] * e)


def constant(R: np.ndarray, n: int) -> Motion3:
    """A fixed rotation repeated over ``n`` steps (zero rates)."""
    return Motion3(np.broadcast_to(R, (n, 3, 3)).copy(), np.zeros((n, 3)), np.zeros((n, 3)))


def _mv(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("nij,nj->ni", R, v)


def _mtv(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("nji,nj->ni", R, v)


def compose(A: Motion3, B: Motion3) -> Motion3:
    """The product A·B: R = R_A R_B, w = R_B^T w_A + w_B, a = R_B^T a_A - w_B × (R_B^T w_A) + a_B."""
    wa_in_b = _mtv(B.R, A.w)
    return Motion3(
        A.R @ B.R,
        wa_in_b + B.w,
        _mtv(B.R, A.a) - np.cross(B.w, wa_in_b) + B.a,
    )


def chain(*parts: Motion3) -> Motion3:
    out = parts[0]
    for p in parts[1:]:
        out = compose(out, p)
    return out


def point_on_body(
    p: np.ndarray, v: np.ndarray, acc: np.ndarray, rot: Motion3,
    d: np.ndarray, dd: np.ndarray | None = None, ddd: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration (nav) of a point at body offset ``d`` (m, body frame).

    ``d`` may be (3,) or (N, 3); ``dd``/``ddd`` are its body-frame first/second derivatives (for a
    point that moves on the body, e.g. soft tissue). Returns (p, v, a) in nav, m, m/s, m/s².
    """
    n = len(p)
    d = np.broadcast_to(d, (n, 3))
    dd = np.zeros((n, 3)) if dd is None else dd
    ddd = np.zeros((n, 3)) if ddd is None else ddd
    w, a = rot.w, rot.a
    w_d = np.cross(w, d)
    pos = p + _mv(rot.R, d)
    vel = v + _mv(rot.R, w_d + dd)
    acc_b = ddd + 2 * np.cross(w, dd) + np.cross(a, d) + np.cross(w, w_d)
    return pos, vel, acc + _mv(rot.R, acc_b)


def specific_force(R: np.ndarray, acc_nav: np.ndarray) -> np.ndarray:
    """Accelerometer reading (N, 3), sensor frame: R^T (a - g_nav), m/s²."""
    return _mtv(R, acc_nav - GRAVITY_NAV)


def _abc_signs(joint: Joint) -> np.ndarray:
    """Signs mapping (a, b, c) of the X-Y-Z decomposition to the clinical angles of ``joint``.

    Derived from :func:`kinestream.conventions.joint_angles_rad` itself so that the inverse used
    here can never disagree with the forward formula.
    """
    signs = np.empty(3)
    for k in range(3):
        angle = 0.1
        R = rot_axis(k, np.array([angle]))[0]
        signs[k] = np.sign(joint_angles_rad(np.eye(3), R, joint)[k])
    return signs


#: joint key -> sign of (a, b, c).
ABC_SIGNS: dict[str, np.ndarray] = {j.key: _abc_signs(j) for j in JOINTS}


def joint_motion(joint: Joint, clinical: np.ndarray, d1: np.ndarray, d2: np.ndarray) -> Motion3:
    """Relative rotation R_P^T R_D = Rx(a) Ry(b) Rz(c) from the clinical angles (N, 3) rad of one joint.

    ``d1``, ``d2``: first and second time derivatives of the clinical angles.
    """
    s = ABC_SIGNS[joint.key]
    abc, dabc, ddabc = clinical * s, d1 * s, d2 * s
    return chain(*(elementary(k, abc[:, k], dabc[:, k], ddabc[:, k]) for k in range(3)))


__all__ = [
    "ABC_SIGNS", "Motion3", "SegmentKinematics", "chain", "compose", "constant", "elementary",
    "joint_motion", "point_on_body", "rot_axis", "specific_force",
]
