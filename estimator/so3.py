"""Batched rotation-matrix helpers for the streaming hot path (plain numpy, no per-call objects).

The streaming estimator turns rotations into angles at every live step and interpolates keyframe
corrections for every refined step; ``scipy.spatial.transform`` builds objects, checks and converts
through quaternions on each call, which costs more than the arithmetic on such small batches. These
functions take stacks of 3×3 matrices (``(..., 3, 3)``, orthonormal to rounding) or rotation vectors
(``(..., 3)``, axis · angle, rad) and agree with scipy to rounding (the tests compare them).
"""

from __future__ import annotations

import numpy as np


def euler_xyz(R: np.ndarray) -> np.ndarray:
    """Intrinsic X-Y-Z angles (a, b, c), rad, of ``R = Rx(a) · Ry(b) · Rz(c)``; shape (..., 3).

    ``b`` lies in [−π/2, π/2], ``a`` and ``c`` in (−π, π] (scipy's ``as_euler("XYZ")`` ranges). At
    ``|b| = π/2`` (gimbal lock, never reached by a joint) ``a`` and ``c`` are not separable.
    """
    a = np.arctan2(-R[..., 1, 2], R[..., 2, 2])
    b = np.arctan2(R[..., 0, 2], np.hypot(R[..., 1, 2], R[..., 2, 2]))
    c = np.arctan2(-R[..., 0, 1], R[..., 0, 0])
    return np.stack([a, b, c], axis=-1)


def exp(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3), rad (Rodrigues' formula)."""
    v = np.asarray(rotvec, dtype=float)
    th2 = np.einsum("...i,...i->...", v, v)
    th = np.sqrt(th2)
    small = th < 1e-6
    safe = np.where(small, 1.0, th)
    # sin(θ)/θ and (1 − cos θ)/θ², with their Taylor series near zero
    s = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    c = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -v[..., 2], v[..., 1]
    K[..., 1, 0], K[..., 1, 2] = v[..., 2], -v[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -v[..., 1], v[..., 0]
    return np.eye(3) + s[..., None, None] * K + c[..., None, None] * (K @ K)


def slerp(R_a: np.ndarray, R_b: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """Geodesic interpolation ``R_a · Exp(f · Log(R_aᵀ R_b))`` of (m, 3, 3) stacks at fractions ``f``.

    Args:
        R_a, R_b: (m, 3, 3) rotations at fraction 0 and 1.
        frac: (n,) fractions (0 … 1 interpolate; outside extrapolate along the same geodesic).

    Returns:
        (n, m, 3, 3); the same rotations as ``scipy.spatial.transform.Slerp`` per column.
    """
    from scipy.spatial.transform import Rotation

    delta = Rotation.from_matrix(np.swapaxes(R_a, -1, -2) @ R_b).as_rotvec()  # (m, 3)
    f = np.asarray(frac, dtype=float)
    return R_a[None] @ exp(f[:, None, None] * delta[None])
