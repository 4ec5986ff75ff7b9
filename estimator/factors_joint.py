"""Joint-centre coincidence factor between two IMUs flanking a joint.

Residual (nav frame, m), keys (x_A: Pose3, x_B: Pose3, s_A: Point3, s_B: Point3)::

    e = (p_A + R_A s_A) - (p_B + R_B s_B)

``s_X`` is the static vector from IMU X to the joint centre in the X frame. With GTSAM's right
perturbation of Pose3 (tangent [rotation, translation]) the Jacobians are
de/dx_A = [-R_A [s_A]x, R_A], de/ds_A = R_A and the negatives for B.

The noise is isotropic (the nav heading is arbitrary, so per-nav-axis sigmas would be meaningless).
"""

from __future__ import annotations

import gtsam
import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """3×3 matrix [v]x with [v]x u = v × u."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def joint_centre_error(R_a, p_a, s_a, R_b, p_b, s_b, want_jacobians: bool = False):
    """Residual (3,) in nav, m; with ``want_jacobians`` also [J_xa (3×6), J_xb, J_sa (3×3), J_sb]."""
    e = (p_a + R_a @ s_a) - (p_b + R_b @ s_b)
    if not want_jacobians:
        return e, None
    J_xa = np.hstack([-R_a @ skew(s_a), R_a])
    J_xb = np.hstack([R_b @ skew(s_b), -R_b])
    return e, [J_xa, J_xb, R_a, -R_b]


def joint_centre_factor(pose_a: int, pose_b: int, vec_a: int, vec_b: int,
                        noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """Build the factor for one joint at one keyframe."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        keys = this.keys()
        xa, xb = values.atPose3(keys[0]), values.atPose3(keys[1])
        e, J = joint_centre_error(xa.rotation().matrix(), xa.translation(), values.atPoint3(keys[2]),
                                  xb.rotation().matrix(), xb.translation(), values.atPoint3(keys[3]),
                                  jacobians is not None)
        if jacobians is not None:
            for i in range(4):
                jacobians[i] = J[i]
        return e

    return gtsam.CustomFactor(noise, [pose_a, pose_b, vec_a, vec_b], error)
