"""Batch runs of the orientation filter over arrays, and fixed-interval smoothing for offline solves.

``run_batch(..., smooth=False)`` drives the same :meth:`OrientationFilter.step` as the streaming
:meth:`OrientationFilter.update`, so both give identical numbers. ``smooth=True`` records every
covariance step of that same forward pass (:class:`kinestream.fusion.ekf.StepRecord`) and runs a
Rauch–Tung–Striebel pass backwards over them in the error space, then corrects every sample. The
smoother reuses the forward pass's measurements and models. (A second filter run backwards from the
end is no substitute: its gravity low-pass has to start in the middle of a motion, where a short mean
of the nav-frame accelerations is far from gravity; on simulated walking that made a two-filter
combination worse than the forward filter.) The result keeps the forward pass's heading gauge,
differs from it only where later measurements say something about earlier states, and equals it at
the last covariance step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinestream.fusion.ekf import OrientationFilter, StepRecord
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
        acc_gated: number of samples the shock gate kept out of the gravity measurement (forward pass).
    """

    t_s: np.ndarray
    q_wxyz: np.ndarray
    gyr_bias_rad_s: np.ndarray
    cov: np.ndarray
    at_rest: np.ndarray
    rejected: int = 0
    gaps: int = 0
    acc_gated: int = 0


def _forward(flt: OrientationFilter, t, acc, gyr, flags) -> tuple[np.ndarray, ...]:
    """Run ``flt`` over the arrays; returns per-sample q, bias, covariance, rest flag and accepted mask."""
    n = len(t)
    q = np.full((n, 4), np.nan)
    b = np.full((n, 3), np.nan)
    cov: list = [None] * n
    rest = np.zeros(n, dtype=bool)
    ok = np.zeros(n, dtype=bool)
    nan_p = np.full((6, 6), np.nan)
    tl, al, gl = t.tolist(), acc.tolist(), gyr.tolist()
    fl = flags.tolist() if flags is not None else None
    step = flt.step
    for i in range(n):
        a, g = al[i], gl[i]
        ok[i] = step(tl[i], a[0], a[1], a[2], g[0], g[1], g[2], fl[i] if fl is not None else 0)
        if flt.initialized:
            q[i] = flt._q
            b[i] = flt._b
            cov[i] = flt.P  # filterpy replaces P on every predict/update, so no copy is needed
            rest[i] = flt.at_rest
        else:
            cov[i] = nan_p
    return q, b, np.stack(cov) if n else np.zeros((0, 6, 6)), rest, ok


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


def _rts(hist: list[StepRecord]) -> tuple[np.ndarray, np.ndarray]:
    """Rauch–Tung–Striebel pass over the recorded covariance steps of the forward filter.

    In error coordinates the forward estimate after each step is zero (the correction has been
    injected), and the prediction of the next step's error from it is zero too, so the smoothed error
    relative to the corrected state of step j is ``d_j = C_j (d_{j+1} + x_{j+1})`` with the gain
    ``C_j = P⁺_j F_{j+1}ᵀ (P⁻_{j+1})⁻¹``; ``x_{j+1}`` is the correction step j+1 injected, which turns an
    error relative to step j+1's corrected state into one relative to its predicted state (first order
    in the attitude). Returns the smoothed errors (M, n) and covariances (M, n, n) per record, n the
    filter's error-state size (attitude, bias, low-pass lag).
    """
    m = len(hist)
    n = hist[-1].P_post.shape[0]
    d = np.zeros((m, n))
    Ps = np.empty((m, n, n))
    Ps[-1] = hist[-1].P_post
    for j in range(m - 2, -1, -1):
        h, nx = hist[j], hist[j + 1]
        PFt = h.P_post if nx.F is None else h.P_post @ nx.F.T
        # C = P⁺ Fᵀ (P⁻)⁻¹, P⁻ symmetric: solve P⁻ Cᵀ = F P⁺
        try:
            C = np.linalg.solve(nx.P_prior, PFt.T).T
        except np.linalg.LinAlgError:  # a state known exactly (the lag of a low-pass just restarted)
            C = np.linalg.lstsq(nx.P_prior, PFt.T, rcond=None)[0].T
        d[j] = C @ (d[j + 1] + nx.x)
        Pj = h.P_post + C @ (Ps[j + 1] - nx.P_prior) @ C.T
        Ps[j] = 0.5 * (Pj + Pj.T)
    return d, Ps


def _smooth(t: np.ndarray, qf: np.ndarray, bf: np.ndarray, Pf: np.ndarray, ok: np.ndarray,
            hist: list[StepRecord]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply the RTS corrections to every sample of the forward pass.

    A sample between records j and j+1 carries the nominal state propagated from record j's corrected
    state; its smoothed error is interpolated in time between ``d_j`` (at record j) and ``d_{j+1} + x_{j+1}``
    (record j+1's error relative to its predicted state, the end of that same propagation). A sample
    that is a record gets its own ``d_j``; rejected samples repeat the sample before them, as in the
    forward pass.
    """
    d, Ps = _rts(hist)
    n = len(t)
    ks = np.array([h.k for h in hist])
    ts = np.array([h.t_s for h in hist])
    xs = np.array([h.x for h in hist])
    # last record at or before each sample (records sharing a sample: the last of them wins)
    j = np.searchsorted(ks, np.arange(n), side="right") - 1
    have = (j >= 0) & ok & np.isfinite(qf[:, 0])
    idx = np.flatnonzero(have)
    ji = j[idx]
    at_rec = ks[ji] == idx
    nxt = np.minimum(ji + 1, len(hist) - 1)
    span = ts[nxt] - ts[ji]
    with np.errstate(invalid="ignore", divide="ignore"):
        inside = (~at_rec) & (nxt > ji) & (span > 0)
        w = np.where(inside, (t[idx] - ts[ji]) / np.where(span > 0, span, 1.0), 0.0)
    w = np.clip(w, 0.0, 1.0)[:, None]
    err = (1.0 - w) * d[ji] + w * (d[nxt] + xs[nxt])
    q = qf.copy()
    b = bf.copy()
    P = Pf.copy()
    qs = _quat_mul(_rotvec_to_quat(err[:, :3]), qf[idx])
    q[idx] = qs / np.linalg.norm(qs, axis=1, keepdims=True)
    b[idx] = bf[idx] + err[:, 3:6]
    P[idx] = Ps[ji, 0:6, 0:6]
    # rejected samples after the first valid one repeat the previous sample's output
    rej = np.flatnonzero(~ok & np.isfinite(qf[:, 0]))
    for i in rej:
        if i > 0:
            q[i], b[i], P[i] = q[i - 1], b[i - 1], P[i - 1]
    return q, b, P


def run_batch(t_s, acc_m_s2, gyr_rad_s, params: FusionParams | None = None, smooth: bool = False,
              flags=None) -> FusionResult:
    """Run the orientation filter over a whole recording of one IMU.

    Args:
        t_s: sample times, (N,), s, increasing (irregular steps and gaps are handled).
        acc_m_s2: specific force, sensor frame, (N, 3), m/s².
        gyr_rad_s: angular rate, sensor frame, (N, 3), rad/s.
        params: filter tuning; defaults when None.
        smooth: False gives exactly the streaming result; True returns the RTS-smoothed forward pass.
        flags: optional (N,) :class:`kinestream.records.SampleFlag` bits.

    Returns:
        :class:`FusionResult`.
    """
    t, acc, gyr, fl = _check_inputs(t_s, acc_m_s2, gyr_rad_s, flags)
    fwd = OrientationFilter(params)
    if smooth:
        fwd.history = []
    qf, bf, Pf, rf, ok = _forward(fwd, t, acc, gyr, fl)
    if not smooth or not fwd.history or len(fwd.history) < 2:
        return FusionResult(t, qf, bf, Pf, rf, fwd.rejected, fwd.gaps, fwd.acc_gated)
    q, b, P = _smooth(t, qf, bf, Pf, ok, fwd.history)
    return FusionResult(t, q, b, P, rf, fwd.rejected, fwd.gaps, fwd.acc_gated)
