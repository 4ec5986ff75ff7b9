"""Hinge factor: the relative angular velocity of two segments lies along the joint axis.

For IMU A (axis ``k_A`` in the A frame) and IMU B, the relative angular velocity seen in A is
``m_A = R_A^T R_B w_B - w_A`` (rad/s). Its component orthogonal to the axis is the residual. Instead
of bioslam's rank-2, dimension-3 vector ``m - (m.k)k`` we project onto the axis' tangent basis
``B(k)`` (GTSAM ``Unit3.basis``, 3×2, orthonormal, ⟂ k): ``e_A = B(k_A)^T m_A`` (dim 2, rad/s). The
squared norm is identical, the Jacobian has full row rank.

The factor is written once per joint and keyframe in *both* flanking frames (dim 4), keys
(x_A, w_A, x_B, w_B, k_A, k_B): that is bioslam's pair of factors merged into one call. Without
``k_B`` it is written in frame A only (dim 2, keys x_A, w_A, x_B, w_B, k_A): the hip, whose hinge
holds in the pelvis frame about the shared pelvis axis (see ``ModelOptions.hip_hinge_thigh``).

Jacobians (right perturbation of rotations, R' = R Exp(θ)):
  d m_A/dθ_A = [u]x with u = R_A^T R_B w_B;  d m_A/dθ_B = -R_AB [w_B]x;
  d m_A/dw_A = -I;  d m_A/dw_B = R_AB;  d e_A/dv_k (Unit3 tangent) = rows m_A^T dB_i/dv.
The hinge residual does not depend on positions (translation columns are zero).
"""

from __future__ import annotations

import gtsam
import numpy as np

from kinestream.estimator.factors_joint import skew


def _half(R_a, w_a, R_b, w_b, k: gtsam.Unit3, want_jacobians: bool):
    """Residual in frame A (2,) and Jacobians wrt (θ_A, w_A, θ_B, w_B, v_k)."""
    R_ab = R_a.T @ R_b
    u = R_ab @ w_b
    m = u - w_a
    if not want_jacobians:
        return k.basis().T @ m, None
    H_basis = np.zeros((6, 2), order="F")
    B = k.basis(H_basis)
    e = B.T @ m
    J_tha = B.T @ skew(u)
    J_thb = -B.T @ R_ab @ skew(w_b)
    J_wa = -B.T
    J_wb = B.T @ R_ab
    J_k = np.vstack([m @ H_basis[0:3, :], m @ H_basis[3:6, :]])
    return e, (J_tha, J_wa, J_thb, J_wb, J_k)


def hinge_error(R_a, w_a, R_b, w_b, k_a: gtsam.Unit3, k_b: gtsam.Unit3 | None,
                want_jacobians: bool = False):
    """Residual (4,) rad/s = [B(k_A)^T m_A, B(k_B)^T m_B]; Jacobians for keys
    (x_A 4×6, w_A 4×3, x_B 4×6, w_B 4×3, k_A 4×2, k_B 4×2) when requested.
    With ``k_B`` None: frame A only, residual (2,) and Jacobians for (x_A, w_A, x_B, w_B, k_A)."""
    ea, Ja = _half(R_a, w_a, R_b, w_b, k_a, want_jacobians)
    z3 = np.zeros((2, 3))
    if k_b is None:
        if not want_jacobians:
            return ea, None
        return ea, [np.hstack([Ja[0], z3]), Ja[1], np.hstack([Ja[2], z3]), Ja[3], Ja[4]]
    eb, Jb = _half(R_b, w_b, R_a, w_a, k_b, want_jacobians)
    e = np.concatenate([ea, eb])
    if not want_jacobians:
        return e, None
    z2 = np.zeros((2, 2))
    J_xa = np.vstack([np.hstack([Ja[0], z3]), np.hstack([Jb[2], z3])])
    J_wa = np.vstack([Ja[1], Jb[3]])
    J_xb = np.vstack([np.hstack([Ja[2], z3]), np.hstack([Jb[0], z3])])
    J_wb = np.vstack([Ja[3], Jb[1]])
    J_ka = np.vstack([Ja[4], z2])
    J_kb = np.vstack([z2, Jb[4]])
    return e, [J_xa, J_wa, J_xb, J_wb, J_ka, J_kb]


def hinge_factor(pose_a: int, w_a: int, pose_b: int, w_b: int, axis_a: int, axis_b: int | None,
                 noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """Build the hinge factor for one joint at one keyframe: two-frame (dim 4), or frame A only
    (dim 2) when ``axis_b`` is None."""
    keys = [pose_a, w_a, pose_b, w_b, axis_a] + ([] if axis_b is None else [axis_b])

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        k = this.keys()
        e, J = hinge_error(values.atPose3(k[0]).rotation().matrix(), values.atVector(k[1]),
                           values.atPose3(k[2]).rotation().matrix(), values.atVector(k[3]),
                           values.atUnit3(k[4]), values.atUnit3(k[5]) if len(k) > 5 else None,
                           jacobians is not None)
        if jacobians is not None:
            for i, Ji in enumerate(J):
                jacobians[i] = Ji
        return e

    return gtsam.CustomFactor(noise, keys, error)
