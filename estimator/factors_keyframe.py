"""All per-keyframe body-model factors of one family merged into one vectorised ``CustomFactor``.

A Python ``CustomFactor`` has a fixed cost per call (the callback, reading values, handing back
Jacobians) that dominates for small residuals. Per keyframe the model has 7 angular-velocity, 6
joint-centre and up to 6 two-frame hinge residuals; here each family is evaluated for the whole
keyframe in one call with batched numpy. The residuals and Jacobians are exactly those of
:mod:`~kinestream.estimator.factors_angvel`, :mod:`~kinestream.estimator.factors_joint` and
:mod:`~kinestream.estimator.factors_hinge` stacked (tests check the equivalence), so the optimum and
the Gaussian noise model are unchanged: a block-diagonal noise with the same sigmas.
"""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np


def _skew_batch(v: np.ndarray) -> np.ndarray:
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def _index(keys: Sequence[int]) -> dict[int, int]:
    return {k: i for i, k in enumerate(keys)}


def joint_centres_factor(pairs: Sequence[tuple[int, int, int, int]], sigma_m: float) -> gtsam.CustomFactor:
    """Joint-centre residuals of several joints at one keyframe, dim 3 per joint (nav, m).

    ``pairs``: (pose_A, pose_B, vec_A, vec_B) keys per joint.
    """
    poses = list(dict.fromkeys([p for a, b, _, _ in pairs for p in (a, b)]))
    vecs = list(dict.fromkeys([v for _, _, va, vb in pairs for v in (va, vb)]))
    keys = poses + vecs
    pi, vi = _index(poses), _index(vecs)
    ia = np.array([pi[a] for a, _, _, _ in pairs])
    ib = np.array([pi[b] for _, b, _, _ in pairs])
    ja = np.array([vi[v] for _, _, v, _ in pairs])
    jb = np.array([vi[v] for _, _, _, v in pairs])
    nj, npz = len(pairs), len(poses)
    rows = np.arange(nj)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        P = [values.atPose3(k) for k in poses]
        R = np.array([x.rotation().matrix() for x in P])
        p = np.array([x.translation() for x in P])
        s = np.array([values.atPoint3(k) for k in vecs])
        Rsa = np.einsum("nij,nj->ni", R[ia], s[ja])
        Rsb = np.einsum("nij,nj->ni", R[ib], s[jb])
        e = (p[ia] + Rsa) - (p[ib] + Rsb)
        if jacobians is not None:
            Jp = np.zeros((nj, 3, npz, 6))
            Jp[rows, :, ia, :3] = -(R[ia] @ _skew_batch(s[ja]))
            Jp[rows, :, ia, 3:] = R[ia]
            Jp[rows, :, ib, :3] = R[ib] @ _skew_batch(s[jb])
            Jp[rows, :, ib, 3:] = -R[ib]
            Jv = np.zeros((nj, 3, len(vecs), 3))
            Jv[rows, :, ja, :] = R[ia]
            Jv[rows, :, jb, :] = -R[ib]
            Jp = Jp.reshape(3 * nj, npz, 6)
            Jv = Jv.reshape(3 * nj, len(vecs), 3)
            for i in range(npz):
                jacobians[i] = Jp[:, i, :]
            for i in range(len(vecs)):
                jacobians[npz + i] = Jv[:, i, :]
        return e.reshape(-1)

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3 * nj, sigma_m), keys, error)


def hinges_factor(joints: Sequence[tuple[int, int, int, int, int, int | None]],
                  sigmas_rad_s: Sequence[float]) -> gtsam.CustomFactor:
    """Hinge residuals (rad/s) of several joints at one keyframe: dim 4 per two-frame joint, dim 2
    per joint whose distal axis is None (frame A only, as
    :func:`~kinestream.estimator.factors_hinge.hinge_factor`).

    ``joints``: (pose_A, w_A, pose_B, w_B, axis_A, axis_B) keys per joint; ``sigmas_rad_s`` per joint.
    Axes may be shared between joints (the pelvis hip axis).
    """
    poses = list(dict.fromkeys([k for j in joints for k in (j[0], j[2])]))
    ws = list(dict.fromkeys([k for j in joints for k in (j[1], j[3])]))
    axes = list(dict.fromkeys([k for j in joints for k in (j[4], j[5]) if k is not None]))
    keys = poses + ws + axes
    pi, wi, ai = _index(poses), _index(ws), _index(axes)
    # the halves (frame pose, frame rate, other pose, other rate, axis) of all joints, in residual
    # row order: joint 0 [A(2), B(2)], joint 1 [A(2)], ...
    halves, sig = [], []
    for j, sigma in zip(joints, sigmas_rad_s, strict=True):
        halves.append(j[:5])
        if j[5] is not None:
            halves.append((j[2], j[3], j[0], j[1], j[5]))
        sig += [sigma] * (2 if j[5] is None else 4)
    fa = np.array([pi[h[0]] for h in halves])
    wa = np.array([wi[h[1]] for h in halves])
    fb = np.array([pi[h[2]] for h in halves])
    wb = np.array([wi[h[3]] for h in halves])
    ka = np.array([ai[h[4]] for h in halves])
    nh = len(halves)
    np_, nw, na = len(poses), len(ws), len(axes)
    hh = np.arange(nh)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        R = np.array([values.atPose3(k).rotation().matrix() for k in poses])
        w = np.array([values.atVector(k) for k in ws])
        Hs = [np.zeros((6, 2), order="F") for _ in axes]
        Bs = np.array([values.atUnit3(k).basis(H) for k, H in zip(axes, Hs, strict=True)])
        Ra, Rb = R[fa], R[fb]
        R_ab = np.swapaxes(Ra, 1, 2) @ Rb
        u = np.einsum("nij,nj->ni", R_ab, w[wb])
        m = u - w[wa]
        B = Bs[ka]  # (nh, 3, 2)
        Bt = np.swapaxes(B, 1, 2)
        e = np.einsum("nji,nj->ni", B, m)  # (nh, 2)
        if jacobians is not None:
            J_tha = Bt @ _skew_batch(u)
            BtR = Bt @ R_ab
            J_thb = -(BtR @ _skew_batch(w[wb]))
            Hb = np.array(Hs)[ka]  # (nh, 6, 2)
            J_k = np.stack([np.einsum("ni,nij->nj", m, Hb[:, 0:3, :]),
                            np.einsum("ni,nij->nj", m, Hb[:, 3:6, :])], axis=1)
            # (half, pose) pairs are unique and fa != fb within a half: plain fancy assignment
            Jx = np.zeros((nh, 2, np_, 6))
            Jx[hh, :, fa, 0:3] = J_tha
            Jx[hh, :, fb, 0:3] = J_thb
            Jw = np.zeros((nh, 2, nw, 3))
            Jw[hh, :, wa] = -Bt
            Jw[hh, :, wb] = BtR
            Jk = np.zeros((nh, 2, na, 2))
            Jk[hh, :, ka] = J_k
            Jx = Jx.reshape(2 * nh, np_, 6)
            Jw = Jw.reshape(2 * nh, nw, 3)
            Jk = Jk.reshape(2 * nh, na, 2)
            for i in range(np_):
                jacobians[i] = Jx[:, i, :]
            for i in range(nw):
                jacobians[np_ + i] = Jw[:, i, :]
            for i in range(na):
                jacobians[np_ + nw + i] = Jk[:, i, :]
        return e.reshape(-1)

    return gtsam.CustomFactor(gtsam.noiseModel.Diagonal.Sigmas(np.array(sig)), keys, error)


def angvels_factor(items: Sequence[tuple[int, int, np.ndarray]], sigma_rad_s: float) -> gtsam.CustomFactor:
    """Angular-velocity residuals w + b_g − w_meas of several IMUs at one keyframe (dim 3 each)."""
    ws = [w for w, _, _ in items]
    bs = [b for _, b, _ in items]
    meas = np.array([np.asarray(m, float) for _, _, m in items])
    n = len(items)
    J_w = [np.zeros((3 * n, 3)) for _ in range(n)]
    J_b = [np.zeros((3 * n, 6)) for _ in range(n)]
    for i in range(n):
        J_w[i][3 * i:3 * i + 3] = np.eye(3)
        J_b[i][3 * i:3 * i + 3, 3:] = np.eye(3)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        w = np.array([values.atVector(k) for k in ws])
        bg = np.array([values.atConstantBias(k).gyroscope() for k in bs])
        if jacobians is not None:
            for i in range(n):
                jacobians[i] = J_w[i]
                jacobians[n + i] = J_b[i]
        return (w + bg - meas).reshape(-1)

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3 * n, sigma_rad_s), ws + bs, error)
