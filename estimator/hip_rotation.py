"""Streaming hip internal/external rotation drift handling (model.md §10.3).

Without a magnetometer only the loose hip hinge observes the slow part of hip rotation (the leg's
heading relative to the pelvis about the femur), so the fixed-lag smoother holds it with a soft
prior toward its running mean since the last (re)calibration: :class:`HipRotationAnchor` keeps that
mean and the health view of the residual drift, :func:`hip_rotation_factor` is the prior.
Rotations are IMU→nav; anatomical frames are given in their IMU frames (columns x, y, z).
"""

from __future__ import annotations

import collections
import math

import gtsam
import numpy as np

from kinestream.estimator.noise import iso


def hip_rotation_rad(R_pelvis: np.ndarray, R_thigh: np.ndarray, M_pelvis: np.ndarray, M_thigh: np.ndarray,
                     sign: float) -> float:
    """Clinical hip rotation (rad) from IMU orientations and anatomical frames (c of R = Rx Ry Rz)."""
    return _rotation_of(_hip_rel(R_pelvis, R_thigh, M_pelvis, M_thigh), sign)


def _hip_rel(R_pelvis, R_thigh, M_pelvis, M_thigh) -> np.ndarray:
    """Femur anatomical frame in the pelvis anatomical frame, (3, 3)."""
    return (R_pelvis @ M_pelvis).T @ (R_thigh @ M_thigh)


def _rotation_of(rel: np.ndarray, sign: float) -> float:
    """Clinical rotation (rad): ``sign`` times c of ``rel = Rx(a) Ry(b) Rz(c)``."""
    return sign * math.atan2(-rel[0, 1], rel[0, 0])


def hip_rotation_factor(key_pelvis: int, key_thigh: int, M_pelvis: np.ndarray, M_thigh: np.ndarray,
                        sign: float, target_rad: float, sigma_rad: float) -> gtsam.CustomFactor:
    """Soft prior (dim 1, rad) pulling the clinical hip rotation at one keyframe toward ``target_rad``.

    Keys: pelvis and thigh IMU poses (Pose3). The residual depends on the rotations only; Jacobians
    are analytic, for right (body-frame) perturbations ``R Exp(w)`` of each rotation.
    """
    Mp, Mt = np.array(M_pelvis), np.array(M_thigh)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        Rp = values.atPose3(this.keys()[0]).rotation().matrix()
        Rt = values.atPose3(this.keys()[1]).rotation().matrix()
        rel = _hip_rel(Rp, Rt, Mp, Mt)
        d = _rotation_of(rel, sign) - target_rad
        e = math.atan2(math.sin(d), math.cos(d))
        if jacobians is not None:
            # psi = atan2(-r01, r00): d psi = (r01 d r00 - r00 d r01) / (r00² + r01²)
            g = np.array([rel[0, 1], -rel[0, 0]]) * (sign / (rel[0, 0] ** 2 + rel[0, 1] ** 2))
            # thigh: d rel = rel [Mt^T w]x, so row 0 changes by r0 × u
            r0 = rel[0]
            d_thigh = np.array([[0.0, -r0[2], r0[1]], [r0[2], 0.0, -r0[0]]])  # rows 0, 1 of [r0]x
            # pelvis: d rel = -[Mp^T w]x rel, so d rel[0, j] = u2 rel[1, j] - u1 rel[2, j]
            d_pelvis = np.array([[0.0, -rel[2, 0], rel[1, 0]], [0.0, -rel[2, 1], rel[1, 1]]])
            jacobians[0] = np.hstack([g @ d_pelvis @ Mp.T, np.zeros(3)]).reshape(1, 6)
            jacobians[1] = np.hstack([g @ d_thigh @ Mt.T, np.zeros(3)]).reshape(1, 6)
        return np.array([e])

    return gtsam.CustomFactor(iso(1, sigma_rad), [key_pelvis, key_thigh], error)


class HipRotationAnchor:
    """Streaming replacement of the batch hip I/E drift heuristic (model.md §10.3).

    Hip internal/external rotation is the heading of the leg relative to the pelvis about the femur:
    without a magnetometer nothing but the loose hip hinge observes its slow part, so left alone it
    random-walks (several degrees per second on simulated home walking). Its long-run mean, on the
    other hand, does not change while the mountings stay put. The anchor keeps, per side, the running
    mean of the refined hip rotation since the last (re)calibration (one value per refined keyframe;
    a sum and a count, so bounded however long it runs) as :attr:`target_deg`, and the estimator adds
    a :func:`hip_rotation_factor` soft prior toward it on every keyframe once ``min_s`` of values
    are in: the slow component is held, ordinary within-stride rotation passes (sigma of several
    degrees per keyframe).

    For health it also fits a least-squares line over the last ``window_s`` seconds:
    :attr:`slope_deg_s` (the residual drift) and :attr:`drifting` (``|slope|`` above
    ``threshold_deg_s``, counted in :attr:`triggers` on each rise).
    """

    def __init__(self, window_s: float = 30.0, threshold_deg_s: float = 0.05, min_s: float = 3.0,
                 fit_min_s: float = 10.0) -> None:
        self.window_s, self.threshold, self.min_s = float(window_s), float(threshold_deg_s), float(min_s)
        self.fit_min_s = min(float(fit_min_s), self.window_s)  # shortest span the trend is fitted over, s
        self._t = {s: collections.deque() for s in ("r", "l")}
        self._v = {s: collections.deque() for s in ("r", "l")}
        self._sum = {"r": 0.0, "l": 0.0}
        self._n = {"r": 0, "l": 0}
        self._t0 = {"r": math.nan, "l": math.nan}
        self.slope_deg_s = {"r": math.nan, "l": math.nan}
        self.drifting = {"r": False, "l": False}
        self.target_deg = {"r": math.nan, "l": math.nan}
        self.triggers = 0

    def active(self, side: str) -> bool:
        """Whether the estimator should pull ``side``'s hip rotation toward :attr:`target_deg`."""
        return math.isfinite(self.target_deg[side])

    def push(self, t_s: float, ie_deg: dict[str, float]) -> None:
        for side, v in ie_deg.items():
            if not math.isfinite(v):
                continue
            tq, vq = self._t[side], self._v[side]
            if vq:  # unwrap against the previous value
                v = vq[-1] + (v - vq[-1] + 180.0) % 360.0 - 180.0
            if not self._n[side]:
                self._t0[side] = t_s
            self._sum[side] += v
            self._n[side] += 1
            if t_s - self._t0[side] >= self.min_s:
                self.target_deg[side] = self._sum[side] / self._n[side]
            tq.append(t_s)
            vq.append(v)
            while tq and tq[0] < t_s - self.window_s:
                tq.popleft()
                vq.popleft()
            if tq[-1] - tq[0] < self.fit_min_s:
                continue
            m = float(np.polyfit(np.asarray(tq) - tq[0], np.asarray(vq), 1)[0])
            self.slope_deg_s[side] = m
            was = self.drifting[side]
            self.drifting[side] = abs(m) > self.threshold
            if self.drifting[side] and not was:
                self.triggers += 1

    def summary(self) -> dict:
        """Health view (JSON-safe, None for not yet known): target (deg) and residual slope (deg/s) per
        side, and the count of drift episodes."""
        def clean(d: dict[str, float]) -> dict[str, float | None]:
            return {k: (round(v, 4) if math.isfinite(v) else None) for k, v in d.items()}

        return {"target_deg": clean(self.target_deg), "slope_deg_s": clean(self.slope_deg_s),
                "drift_episodes": self.triggers}
