"""Batch runs of the orientation filter over arrays, and forward–backward smoothing for offline solves.

``run_batch(..., smooth=False)`` drives the same :meth:`OrientationFilter.step` as the streaming
:meth:`OrientationFilter.update`, so both give identical numbers. ``smooth=True`` also runs the filter
backwards in time (gyroscope negated, started from the forward pass's final state so both passes share
the heading gauge) and fuses the two estimates per sample in the nav-frame error space with their
covariances (two-filter combination). The heading of the result is continuous: near the start the
forward pass (small heading covariance) dominates, near the end the backward pass, which starts from
the forward end state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinestream.fusion.ekf import OrientationFilter
from kinestream.fusion.params import FusionParams


@dataclass(frozen=True, slots=True)
class FusionResult:
    """Per-sample output of :func:`run_batch`.

    Attributes:
        t_s: sample times, (N,), s.
        q_wxyz: orientation sensor → nav, unit quaternions scalar first, (N, 4); NaN rows before the first
            valid sample.
        gyr_bias_rad_s: gyroscope bias estimate in the sensor frame, (N, 3), rad/s.
        cov: error covariance per sample, (N, 6, 6), of [attitude error (rad, nav frame), bias error
            (rad/s)]; between covariance steps it holds the last step's value.
        at_rest: rest detector decision, (N,) bool.
        rejected: number of rejected samples (forward pass).
        gaps: number of gaps that were not integrated (forward pass).
    """

    t_s: np.ndarray
    q_wxyz: np.ndarray
    gyr_bias_rad_s: np.ndarray
    cov: np.ndarray
    at_rest: np.ndarray
    rejected: int = 0
    gaps: int = 0


def _forward(flt: OrientationFilter, t, acc, gyr, flags) -> tuple[np.ndarray, ...]:
    n = len(t)
    q = np.full((n, 4), np.nan)
    b = np.full((n, 3), np.nan)
    cov: list = [None] * n
    rest = np.zeros(n, dtype=bool)
    nan_p = np.full((6, 6), np.nan)
    tl, al, gl = t.tolist(), acc.tolist(), gyr.tolist()
    fl = flags.tolist() if flags is not None else None
    step = flt.step
    for i in range(n):
        a, g = al[i], gl[i]
        step(tl[i], a[0], a[1], a[2], g[0], g[1], g[2], fl[i] if fl is not None else 0)
        if flt.initialized:
            q[i] = flt._q
            b[i] = flt._b
            cov[i] = flt.kf.P  # filterpy replaces P on every predict/update, so no copy is needed
            rest[i] = flt.at_rest
        else:
            cov[i] = nan_p
    return q, b, np.stack(cov) if n else np.zeros((0, 6, 6)), rest


def _check_inputs(t_s, acc_m_s2, gyr_rad_s, flags):
    t = np.asarray(t_s, dtype=float).reshape(-1)
    acc = np.asarray(acc_m_s2, dtype=float)
    gyr = np.asarray(gyr_rad_s, dtype=float)
    if acc.shape != (len(t), 3) or gyr.shape != (len(t), 3):
        raise ValueError(f"run_batch: expected acc and gyr of shape ({len(t)}, 3), got {acc.shape} and "
                         f"{gyr.shape}")
    fl = None
    if flags is not None:
        fl = np.asarray(flags, dtype=np.int64).reshape(-1)
        if fl.shape != t.shape:
            raise ValueError(f"run_batch: flags must have shape ({len(t)},), got {fl.shape}")
    return t, acc, gyr, fl


def _rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    ang = np.linalg.norm(v, axis=1)
    half = 0.5 * ang
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(ang > 1e-12, np.sin(half) / np.where(ang > 1e-12, ang, 1.0), 0.5)
    return np.column_stack([np.cos(half), v * s[:, None]])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.column_stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def _quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (N, 3) of unit quaternions (N, 4), taking the short way round."""
    q = np.where(q[:, :1] < 0, -q, q)
    vn = np.linalg.norm(q[:, 1:], axis=1)
    ang = 2.0 * np.arctan2(vn, q[:, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(vn > 1e-12, ang / np.where(vn > 1e-12, vn, 1.0), 2.0)
    return q[:, 1:] * s[:, None]


def run_batch(t_s, acc_m_s2, gyr_rad_s, params: FusionParams | None = None, smooth: bool = False,
              flags=None) -> FusionResult:
    """Run the orientation filter over a whole recording of one IMU.

    Args:
        t_s: sample times, (N,), s, increasing (irregular steps and gaps are handled).
        acc_m_s2: specific force, sensor frame, (N, 3), m/s².
        gyr_rad_s: angular rate, sensor frame, (N, 3), rad/s.
        params: filter tuning; defaults when None.
        smooth: False gives exactly the streaming result; True fuses a forward and a backward pass.
        flags: optional (N,) :class:`kinestream.records.SampleFlag` bits.

    Returns:
        :class:`FusionResult`.
    """
    t, acc, gyr, fl = _check_inputs(t_s, acc_m_s2, gyr_rad_s, flags)
    fwd = OrientationFilter(params)
    qf, bf, Pf, rf = _forward(fwd, t, acc, gyr, fl)
    if not smooth or not fwd.initialized or len(t) < 2:
        return FusionResult(t, qf, bf, Pf, rf, fwd.rejected, fwd.gaps)

    # backward pass: time reversed and gyroscope negated; the backward filter sees the bias as -b. With
    # midpoint integration the interval [t_k, t_k+1] uses the same two samples in both directions;
    # otherwise the gyroscope is shifted so that the rate applied over it is still the one at t_k+1.
    p = fwd.params
    if p.gyr_midpoint:
        gyr_b = -gyr
        fl_b = fl
    else:
        gyr_b = np.empty_like(gyr)
        gyr_b[:-1] = -gyr[1:]
        gyr_b[-1] = -gyr[-1]
        fl_b = None
        if fl is not None:
            fl_b = fl.copy()
            fl_b[:-1] |= fl[1:]
    last = int(np.flatnonzero(~np.isnan(qf[:, 0]))[-1])
    sign = np.diag([1.0, 1.0, 1.0, -1.0, -1.0, -1.0])
    bwd = OrientationFilter(params)
    bwd.set_state(-t[last], qf[last], -bf[last], sign @ Pf[last] @ sign)
    qb, bb, Pb, rb = _forward(bwd, -t[::-1], acc[::-1], gyr_b[::-1], None if fl_b is None else fl_b[::-1])
    qb, bb, Pb, rb = qb[::-1], -bb[::-1], (sign @ Pb @ sign)[::-1], rb[::-1]

    ok_f = ~np.isnan(qf[:, 0])
    ok_b = ~np.isnan(qb[:, 0])
    both = ok_f & ok_b
    q = np.where(ok_f[:, None], qf, qb)
    b = np.where(ok_f[:, None], bf, bb)
    P = np.where(ok_f[:, None, None], Pf, Pb)
    if both.any():
        i = np.flatnonzero(both)
        dqi = _quat_mul(qb[i], qf[i] * np.array([1.0, -1.0, -1.0, -1.0]))  # R_b = Exp(d) R_f
        d = np.concatenate([_quat_log(dqi), bb[i] - bf[i]], axis=1)
        S = Pf[i] + Pb[i]
        # K = Pf S^-1 (S and Pf symmetric): solve S K^T = Pf
        K = np.transpose(np.linalg.solve(S, Pf[i]), (0, 2, 1))
        x = np.einsum("nij,nj->ni", K, d)
        qs = _quat_mul(_rotvec_to_quat(x[:, :3]), qf[i])
        q[i] = qs / np.linalg.norm(qs, axis=1, keepdims=True)
        b[i] = bf[i] + x[:, 3:]
        Ps = Pf[i] - K @ Pf[i]
        P[i] = 0.5 * (Ps + np.transpose(Ps, (0, 2, 1)))
    return FusionResult(t, q, b, P, rf | rb, fwd.rejected, fwd.gaps)
