"""Donning, doffing and sensor slip: detection and re-identification of the IMU mountings.

At home the sensors are taken off at night and strapped on again in the morning, never in exactly
the same place, and a strap may slide round a limb during the day. Both change the IMU→joint
vectors and hinge axes (IMU frames) that the smoother holds as static variables. This module holds
the pure logic; :class:`~kinestream.estimator.mounting_watch.MountingWatch` calls it.

* :class:`DonningDetector`: whole-body stillness (every IMU turning slower than ``rest_rate_rad_s``
  and its specific force steady) for at least ``doff_min_s`` seconds means the sensors are off the
  body (or the subject kept utterly still for that long); movement again afterwards is a *donning*.
  A donning only asks for a mounting check: whether anything moved is decided by the data.
* :class:`StepBuffer`: bounded ring buffer (about ``buffer_s`` seconds at ~``rate_hz``) of recent
  grid steps: specific force, bias-corrected rate, fused orientation, missing flags.
* :func:`identify`: re-identification of vectors and axes on the buffer with
  :func:`kinestream.estimator.init.initialise` (the warm-up's batch identification).
* :class:`SlipMonitor`: continuous per-step test that each joint's rates still fit the current
  hinge axes (:func:`hinge_terms`, residual ratio per 1 s block, short median against a long
  median baseline); a trip names the IMU(s) (:func:`suspects_of`) and starts a slip check early.
* :func:`compare_mountings`: per IMU, a mounting-invariant comparison of two sets of statics. Each
  IMU gets a *mounting frame* built only from quantities fixed to that IMU (its hinge axis and the
  direction between its joint centres, or the pelvis up direction): a sensor that did not move on
  its segment has the same frame whatever the walk, a sensor turned by θ on its segment has its
  frame turned by θ. The test statistic is the rotation angle between the two frames, plus the
  change of the IMU's joint-centre vectors perpendicular to its flexion axis (the component the
  identification determines; along the axis it is a gauge choice).

Thresholds (:class:`RecalibrationOptions`) sit above the identification's own scatter on unchanged
mountings, measured on simulated walks and the shared recordings (docs/recalibration.md).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from kinestream.conventions import JOINTS, SEGMENTS
from kinestream.estimator import frames, init

log = logging.getLogger(__name__)

_NSEG = len(SEGMENTS)


@dataclass(frozen=True)
class RecalibrationOptions:
    """Settings of donning/slip detection and re-calibration (times in s of data).

    Attributes:
        enabled: run the detection at all.
        rest_rate_rad_s: an IMU is at rest below this bias-corrected rate, rad/s.
        rest_acc_dev_m_s2: ... and with its specific force within this of its 1 s running mean, m/s².
        doff_min_s: whole-body rest for this long counts as the sensors being off the body.
        don_motion_s: movement (any IMU above ``motion_rate_rad_s``) for this long after a doffing
            is a donning.
        motion_rate_rad_s: rate of "movement", rad/s.
        don_skip_s: after a donning the buffer starts this much later (the strapping-on itself is
            not movement of a body with sensors on it), s.
        buffer_s: length of the re-identification buffer, s.
        buffer_rate_hz: sample rate of the buffer (grid steps are decimated to it), Hz.
        min_moving_fraction: a buffer is used only when at least this fraction of it is movement.
        slip_check_s: period of the slip check during ordinary streaming (0: never), s.
        max_angle_deg: a mounting frame turned by more than this (per segment kind: pelvis, thigh,
            shank, foot) is a changed mounting, deg. The identification's own scatter on unchanged
            mountings sets it: on the simulator thighs and shanks ≤ 1.0°, the pelvis up to 5.2°, the
            feet up to 9.4°; a real knee's axes 2.3-4.2° between 10-15 s parts of one walk
            (docs/recalibration.md).
        max_shift_m: a joint-centre vector changed by more than this (perpendicular to the flexion
            axis) is a changed mounting, m.
        recheck_fraction: a periodic check that finds an IMU beyond this fraction of its thresholds
            (but not beyond them) is confirmed on a fresh buffer all the same: a buffer over a slip
            reads only part of the turn.
        reference_fraction: a better-fitting identification replaces the reference only when every
            IMU is within this fraction of its thresholds (one part of the way to a new mounting
            would hide the rest of the turn from later checks).
        max_rms_ratio / max_rms_excess_m_s2 / max_hinge_excess: quality gate of a re-identification
            against the reference one, per joint: residual RMS of the joint-centre fit at most
            ``ratio * reference + excess`` and hinge ratio (second/first singular value of the
            relative rate) at most ``reference + max_hinge_excess``; an IMU with a joint outside the
            gate is *inconclusive* (not compared). Windows with movement the hinge/joint model
            does not fit (stopping, starting, shuffling) fail it.
        max_vector_m: plausibility gate: an IMU whose re-identified joint-centre vectors are longer
            than this (per segment kind: pelvis, thigh, shank, foot), m, is inconclusive (a window
            that did not excite the joint lets the centre run off along a poorly determined
            direction).
        max_attempts: a pending donning/slip check retried this many times on inconclusive buffers.
        prior_vector_sigma_m / prior_axis_sigma_rad: priors on re-identified statics at the restart.
        anchor_tilt_sigma_rad / anchor_heading_sigma_rad: pose priors of the re-calibrated IMUs at
            the smoother's restart, around the re-identification's alignment (nav frame), rad.
        settle_s: after a re-calibration the affected joints are flagged not observable this long.
        check_delay_s: a check's re-identification runs on a background thread over a copy of the
            buffer and its result is applied this much data time after the buffer was taken (waiting
            for the thread only if it is not done by then): the live output never stalls on it, and a
            replay gives the same result however fast it runs, s.
        monitor: run the continuous hinge-residual monitor (:class:`SlipMonitor`), which starts a
            slip check as soon as an IMU's rates stop fitting its hinge axes.
        monitor_block_s: the monitor's normalised residual is computed per block of this length, s.
        monitor_min_rate_rad_s: a block counts only when the RMS rate of the joint's two IMUs
            (root of the mean of ``|w_p|² + |w_d|²``) is at least this, rad/s (stops and standing
            carry no hinge information).
        monitor_short_blocks: the short statistic is the median of this many newest counted blocks.
        monitor_long_blocks / monitor_min_blocks: the baseline is the median of up to this many
            newest counted blocks (at least ``monitor_min_blocks`` before the monitor can trip).
        monitor_ratio: a joint trips when its short statistic exceeds this times its baseline.
    """

    enabled: bool = True
    rest_rate_rad_s: float = 0.08
    rest_acc_dev_m_s2: float = 0.3
    doff_min_s: float = 60.0
    don_motion_s: float = 1.0
    motion_rate_rad_s: float = 1.0
    don_skip_s: float = 5.0
    buffer_s: float = 30.0
    buffer_rate_hz: float = 100.0
    min_moving_fraction: float = 0.6
    slip_check_s: float = 120.0
    max_angle_deg: tuple[float, float, float, float] = (15.0, 7.0, 7.0, 15.0)
    max_shift_m: float = 0.05
    recheck_fraction: float = 0.5
    reference_fraction: float = 0.25
    max_rms_ratio: float = 1.5
    max_rms_excess_m_s2: float = 0.2
    max_hinge_excess: float = 0.1
    max_vector_m: tuple[float, float, float, float] = (0.25, 0.45, 0.45, 0.2)
    max_attempts: int = 3
    prior_vector_sigma_m: float = 0.1
    prior_axis_sigma_rad: float = 0.3
    anchor_tilt_sigma_rad: float = 0.05
    anchor_heading_sigma_rad: float = 0.1
    settle_s: float = 10.0
    check_delay_s: float = 15.0
    monitor: bool = True
    monitor_block_s: float = 1.0
    monitor_min_rate_rad_s: float = 1.0
    monitor_short_blocks: int = 7
    monitor_long_blocks: int = 120
    monitor_min_blocks: int = 20
    monitor_ratio: float = 1.25


class DonningDetector:
    """Whole-body rest → off the body; movement again → donned (see the module docstring).

    Feed :meth:`push` with every grid step's per-IMU rate norms and specific forces; it returns
    ``"doffed"`` when the rest has lasted ``doff_min_s``, ``"donned"`` when movement follows, else
    None. IMUs without data at a step do not count.
    """

    def __init__(self, opts: RecalibrationOptions | None = None) -> None:
        self.opts = opts if opts is not None else RecalibrationOptions()
        self._rest_since = math.nan
        self._move_since = math.nan
        self._last_move = -math.inf
        self._acc_mean: np.ndarray | None = None
        self._last_t = math.nan
        self.off = False
        self.doffings = 0
        self.donnings = 0

    def push(self, t_s: float, rates_rad_s: np.ndarray, acc_m_s2: np.ndarray,
             present: np.ndarray | None = None) -> str | None:
        """One step. ``rates_rad_s``: (7,) rate norms (bias-corrected); ``acc_m_s2``: (7, 3)."""
        o = self.opts
        ok = np.ones(len(rates_rad_s), bool) if present is None else np.asarray(present, bool)
        ok = ok & np.isfinite(rates_rad_s) & np.all(np.isfinite(acc_m_s2), axis=1)
        if not ok.any():
            return None
        dt = 0.0 if math.isnan(self._last_t) else max(0.0, t_s - self._last_t)
        self._last_t = t_s
        acc = np.asarray(acc_m_s2, float)
        if self._acc_mean is None:
            self._acc_mean = acc.copy()
        a = min(1.0, dt / 1.0)
        dev = np.linalg.norm(acc - self._acc_mean, axis=1)
        self._acc_mean = np.where(np.isfinite(acc), (1.0 - a) * self._acc_mean + a * acc, self._acc_mean)
        rest = bool(np.all(rates_rad_s[ok] < o.rest_rate_rad_s) and np.all(dev[ok] < o.rest_acc_dev_m_s2))
        moving = bool(np.any(rates_rad_s[ok] > o.motion_rate_rad_s))
        if moving:
            self._last_move = t_s
        if rest:
            if math.isnan(self._rest_since):
                self._rest_since = t_s
            if not self.off and t_s - self._rest_since >= o.doff_min_s:
                self.off = True
                self.doffings += 1
                self._move_since = math.nan
                return "doffed"
        else:
            self._rest_since = math.nan
        if not self.off:
            return None
        # movement after the rest: its start, forgotten after a second without movement (so a knock
        # on the table is not a donning, while the gaps between steps of a walk are bridged)
        if not math.isnan(self._move_since) and t_s - self._last_move > max(1.0, o.don_motion_s):
            self._move_since = math.nan
        if moving:
            if math.isnan(self._move_since):
                self._move_since = t_s
            if t_s - self._move_since >= o.don_motion_s:
                self.off = False
                self._move_since = math.nan
                self.donnings += 1
                return "donned"
        return None


class StepBuffer:
    """Ring buffer of recent grid steps at ~``rate_hz`` (bounded: ``buffer_s * rate_hz`` rows).

    Rows: time (s), specific force (7, 3) m/s² and bias-corrected rate (7, 3) rad/s in IMU frames,
    fused orientation (7, 3, 3) IMU→nav, the fusion's gyro bias (7, 3) rad/s, missing flags (7,),
    a movement flag.
    """

    def __init__(self, buffer_s: float, rate_hz: float, grid_rate_hz: float,
                 motion_rate_rad_s: float) -> None:
        self.every = max(1, int(round(grid_rate_hz / rate_hz)))
        self.rate_hz = grid_rate_hz / self.every
        self.n = max(10, int(round(buffer_s * self.rate_hz)))
        self.motion_rate = float(motion_rate_rad_s)
        self.t = np.zeros(self.n)
        self.acc = np.zeros((self.n, _NSEG, 3))
        self.gyr = np.zeros((self.n, _NSEG, 3))
        self.R = np.zeros((self.n, _NSEG, 3, 3))
        self.bias = np.zeros((self.n, _NSEG, 3))
        self.missing = np.zeros((self.n, _NSEG), bool)
        self.moving = np.zeros(self.n, bool)
        self._i = 0
        self._count = 0
        self._seen = 0
        self._moving_n = 0

    def clear(self) -> None:
        self._i = 0
        self._count = 0
        self._moving_n = 0

    def __len__(self) -> int:
        return self._count

    def push(self, t_s: float, acc: np.ndarray, gyr_corrected: np.ndarray, R_fused: np.ndarray,
             missing: np.ndarray, gyr_bias: np.ndarray | None = None) -> None:
        """Offer one grid step (every ``every``-th is kept)."""
        self._seen += 1
        if (self._seen - 1) % self.every:
            return
        i = self._i
        self.t[i] = t_s
        self.acc[i] = acc
        self.gyr[i] = gyr_corrected
        self.R[i] = R_fused
        self.bias[i] = 0.0 if gyr_bias is None else gyr_bias
        self.missing[i] = missing
        rates = np.linalg.norm(gyr_corrected[1:], axis=1)
        live = ~missing[1:]
        if self._count == self.n:
            self._moving_n -= int(self.moving[i])  # the row overwritten
        self.moving[i] = bool(live.any() and np.any(rates[live] > self.motion_rate))
        self._moving_n += int(self.moving[i])
        self._i = (i + 1) % self.n
        self._count = min(self.n, self._count + 1)

    @property
    def full(self) -> bool:
        return self._count == self.n

    @property
    def span_s(self) -> float:
        if self._count < 2:
            return 0.0
        order = self._order()
        return float(self.t[order[-1]] - self.t[order[0]])

    def moving_fraction(self) -> float:
        return self._moving_n / self._count if self._count else 0.0

    def _order(self) -> np.ndarray:
        if self._count < self.n:
            return np.arange(self._count)
        return (self._i + np.arange(self.n)) % self.n

    def median_bias(self) -> np.ndarray:
        """(7, 3) median of the fusion gyro bias over the buffer's rows with data, rad/s."""
        o = self._order()
        out = np.zeros((_NSEG, 3))
        for i in range(_NSEG):
            have = ~self.missing[o, i]
            if have.any():
                out[i] = np.median(self.bias[o][have, i], axis=0)
        return out

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t, acc, gyr, R, missing) in time order (copies)."""
        o = self._order()
        return (self.t[o].copy(), self.acc[o].copy(), self.gyr[o].copy(), self.R[o].copy(),
                self.missing[o].copy())


#: Per joint (``JOINTS`` order): the hinge axis names in its proximal and distal IMU frames.
HINGE_AXES: tuple[tuple[str, str], ...] = tuple(
    ("hip@pelvis" if j.name == "hip" else f"{j.key}@{j.proximal}", f"{j.key}@{j.distal}") for j in JOINTS)
_PROX = np.array([SEGMENTS.index(j.proximal) for j in JOINTS])
_DIST = np.array([SEGMENTS.index(j.distal) for j in JOINTS])


def hinge_terms(w_p: np.ndarray, w_d: np.ndarray, k_p: np.ndarray, k_d: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orientation-free hinge test of joints with proximal / distal rates ``w_p`` / ``w_d``
    ((..., 3), rad/s, each in its IMU frame) and unit hinge axes ``k_p`` / ``k_d`` (IMU frames).

    About a hinge the two segments' rates differ only by a rate about the common axis, so their
    components perpendicular to it have the same length: the residual ``e = a_p - a_d`` of the
    off-axis rates ``a_p = |w_p × k_p|`` and ``a_d = |w_d × k_d|`` is zero whatever the
    orientations (Seel, Schauer & Raisch 2012, the hinge constraint of their joint-axis
    identification). An IMU turned on its segment by θ about a direction across its hinge axis
    reads the rate about the true axis into its own off-axis rate (times up to sin θ). Returns
    ``a_p``, ``a_d`` (rad/s) and the signal power ``|w_p|² + |w_d|²`` ((rad/s)²) they are
    normalised with.
    """
    pp, dd = (w_p * w_p).sum(-1), (w_d * w_d).sum(-1)
    cp, cd = (w_p * k_p).sum(-1), (w_d * k_d).sum(-1)
    # |w × k|² = |w|² - (w·k)² for a unit k (cheaper than the cross product on the per-step path)
    return np.sqrt(np.maximum(pp - cp * cp, 0.0)), np.sqrt(np.maximum(dd - cd * cd, 0.0)), pp + dd


def suspects_of(rise_p: dict[str, float], rise_d: dict[str, float], tripped: tuple[str, ...]
                ) -> frozenset[str]:
    """The IMU(s) that explain the ``tripped`` joints (``knee_r`` ...).

    ``rise_p`` / ``rise_d``: per monitored joint, the relative change (short statistic over
    baseline, minus one) of its proximal / distal IMU's off-axis rate (:func:`hinge_terms`). An IMU
    turned on its segment reads part of its own flexion rate into its off-axis rate at every joint
    it belongs to, while the other IMU of each joint reads as before. The misread rate adds to the
    segment's own off-axis rate as a vector, so that term may rise or (where the two are correlated
    over the stride) fall. Of the IMUs of the tripped joints, the one whose off-axis rates changed
    most (mean magnitude over its joints) is named, several on a tie.
    """
    by_key = {j.key: j for j in JOINTS}

    def score(seg: str) -> float:
        own = [abs(rise_p[k]) if by_key[k].proximal == seg else abs(rise_d[k])
               for k in SEGMENT_JOINTS[seg] if k in rise_p]
        return float(np.mean(own))

    cand = {seg: score(seg) for k in tripped for seg in (by_key[k].proximal, by_key[k].distal)}
    best = max(cand.values())
    return frozenset(seg for seg, v in cand.items() if v >= best)


@dataclass(frozen=True)
class MonitorTrip:
    """A trip of :class:`SlipMonitor`: time (s), the joints whose residual rose, the suspected IMUs,
    and per tripped joint the short statistic and the baseline (residual RMS over signal RMS)."""

    t_s: float
    joints: tuple[str, ...]
    segments: frozenset[str]
    short: dict[str, float]
    baseline: dict[str, float]

    def summary(self) -> dict:
        """JSON-safe view for health."""
        return {"t_s": round(self.t_s, 3), "joints": list(self.joints),
                "segments": [s for s in SEGMENTS if s in self.segments],
                "short": {j: round(v, 3) for j, v in self.short.items()},
                "baseline": {j: round(v, 3) for j, v in self.baseline.items()}}


class SlipMonitor:
    """Continuous check that each joint's IMU rates still fit the current hinge axes.

    Per grid step (:meth:`push`, bias-corrected rates of the seven IMUs) and joint it accumulates
    the :func:`hinge_terms`: the residual power ``e²``, the two off-axis powers ``a_p²``, ``a_d²``
    and the signal power ``s²``. Per block of ``monitor_block_s`` each gives one ratio
    ``sqrt(sum x² / sum s²)`` (dimensionless, so walking speed does not change it), kept only when
    the joint moved (RMS rate at least ``monitor_min_rate_rad_s``). Per joint a ring of the newest
    ``monitor_long_blocks`` blocks holds the baseline (median) and the newest
    ``monitor_short_blocks`` the short statistic (median): a transient (a stop, a turn, a stumble)
    of fewer than half the short blocks does not move it, a slip of an IMU raises it within a few
    blocks of walking. A joint *trips* when its short residual ratio exceeds ``monitor_ratio``
    times its baseline; :meth:`push` then returns a :class:`MonitorTrip` naming the IMU whose
    off-axis rates changed most (:func:`suspects_of`). Memory is bounded (6 rings of
    ``3 × monitor_long_blocks`` values); per step the cost is a few vector operations.
    """

    def __init__(self, opts: RecalibrationOptions | None = None) -> None:
        self.opts = opts if opts is not None else RecalibrationOptions()
        n = len(JOINTS)
        self._kp = np.zeros((n, 3))
        self._kd = np.zeros((n, 3))
        self._on = np.zeros(n, bool)
        #: per joint, the block ratios (residual, proximal, distal off-axis rate), newest first
        self._ring = np.full((n, 3, max(1, self.opts.monitor_long_blocks)), np.nan)
        self.trips = 0
        self.last_trip: MonitorTrip | None = None
        self.reset()

    def set_axes(self, axes: dict[str, np.ndarray], skip: frozenset[str] = frozenset()) -> None:
        """Current hinge axes (unit, IMU frames, :data:`HINGE_AXES` names); joints with an IMU in
        ``skip`` (absent, or not described by the model) are not monitored."""
        for i, (j, (a_p, a_d)) in enumerate(zip(JOINTS, HINGE_AXES, strict=True)):
            self._on[i] = a_p in axes and a_d in axes and not {j.proximal, j.distal} & skip
            if self._on[i]:
                self._kp[i] = np.asarray(axes[a_p], float)
                self._kd[i] = np.asarray(axes[a_d], float)

    def reset(self) -> None:
        """Forget the baseline (new statics, a donning, or a residual level the mounting check found
        to be no mounting change)."""
        self._ring[:] = np.nan
        self._count = np.zeros(len(JOINTS), int)
        self._block_t0 = math.nan
        self._sums = np.zeros((len(JOINTS), 4))  # e², a_p², a_d², s²
        self._n = np.zeros(len(JOINTS), int)

    def push(self, t_s: float, rates_rad_s: np.ndarray, present: np.ndarray) -> MonitorTrip | None:
        """One step: ``rates_rad_s`` (7, 3) bias-corrected rates (IMU frames, rad/s), ``present``
        (7,) which IMUs have data. Returns a trip at the end of a block, else None."""
        if math.isnan(self._block_t0):
            self._block_t0 = t_s
        a_p, a_d, s2 = hinge_terms(rates_rad_s[_PROX], rates_rad_s[_DIST], self._kp, self._kd)
        ok = self._on & present[_PROX] & present[_DIST]
        e = a_p - a_d
        self._sums += np.stack([e * e, a_p * a_p, a_d * a_d, s2], axis=1) * ok[:, None]
        self._n += ok
        if t_s - self._block_t0 < self.opts.monitor_block_s:
            return None
        s2_sum = self._sums[:, 3]
        moved = (self._n > 0) & (s2_sum >= self._n * self.opts.monitor_min_rate_rad_s ** 2)
        r = np.full((len(JOINTS), 3), np.nan)
        r[moved] = np.sqrt(self._sums[moved, :3] / s2_sum[moved, None])
        self._block_t0 = t_s
        self._sums[:] = 0.0
        self._n[:] = 0
        return self.push_block(t_s, r)

    def push_block(self, t_s: float, r: np.ndarray) -> MonitorTrip | None:
        """One block's ratios per joint ((6, 3): residual, proximal and distal off-axis rate, each
        over the signal RMS; NaN rows: not counted); a trip or None."""
        o = self.opts
        counted = np.isfinite(r[:, 0])
        if not counted.any():
            return None
        # each joint's rows hold its own counted blocks, newest first (a joint not counted in this
        # block is not shifted)
        self._ring[counted] = np.roll(self._ring[counted], 1, axis=2)
        self._ring[counted, :, 0] = r[counted]
        self._count[counted] = np.minimum(self._ring.shape[2], self._count[counted] + 1)
        armed = counted & (self._count >= max(o.monitor_min_blocks, o.monitor_short_blocks))
        if not armed.any():
            return None
        short = np.median(self._ring[armed, :, :o.monitor_short_blocks], axis=2)  # (n, 3)
        base = np.nanmedian(self._ring[armed], axis=2)
        hit = short[:, 0] > o.monitor_ratio * base[:, 0]
        if not hit.any():
            return None
        idx = np.flatnonzero(armed)[hit]
        keys = tuple(JOINTS[i].key for i in idx)
        names = [JOINTS[i].key for i in np.flatnonzero(armed)]
        rise = short / base - 1.0
        trip = MonitorTrip(t_s, keys, suspects_of(dict(zip(names, rise[:, 1], strict=True)),
                                                  dict(zip(names, rise[:, 2], strict=True)), keys),
                           dict(zip(keys, short[hit, 0].tolist(), strict=True)),
                           dict(zip(keys, base[hit, 0].tolist(), strict=True)))
        self.trips += 1
        self.last_trip = trip
        return trip


@dataclass
class Identified:
    """Statics re-identified on a buffer (IMU frames): vectors (m), unit axes, pelvis up, foot frames."""

    vectors: dict[str, np.ndarray]
    axes: dict[str, np.ndarray]
    pelvis_up: np.ndarray
    foot_M: dict[str, np.ndarray]
    R_end: np.ndarray  #: (7, 3, 3) heading-aligned orientations at the buffer's last row (pelvis nav)
    R_fused_end: np.ndarray  #: (7, 3, 3) fused orientations at the buffer's last row
    absent: frozenset[str]
    cpu_s: float
    #: (7, 3) median fusion gyro bias over the buffer, rad/s (None: not known)
    gyr_bias: np.ndarray | None = None
    #: joint key (``knee_r`` ...) -> (residual RMS of the joint-centre fit, m/s²; hinge ratio, second
    #: over first singular value of the relative rate)
    quality: dict[str, tuple[float, float]] = field(default_factory=dict)


#: Fraction of a buffer a segment may miss and still be identified (gaps bridged by interpolation).
_MISSING_MAX = 0.1


def identify(buf: StepBuffer, exclude: frozenset[str] = frozenset()) -> Identified:
    """Re-identify vectors and axes on the buffer (:func:`init.initialise` without known statics).

    ``exclude``: segments treated as absent (e.g. absent since the start). Segments missing more than
    10 % of the buffer are absent too.
    """
    c0 = time.thread_time()
    t, acc, gyr, R, missing = buf.arrays()
    absent = set(exclude)
    A, G, RF = {}, {}, {}
    for i, seg in enumerate(SEGMENTS):
        have = ~missing[:, i]
        if have.mean() < 1.0 - _MISSING_MAX:
            absent.add(seg)
        a, g = acc[:, i].copy(), gyr[:, i].copy()
        if not have.all() and have.any():
            for c in range(3):
                a[~have, c] = np.interp(t[~have], t[have], a[have, c])
                g[~have, c] = np.interp(t[~have], t[have], g[have, c])
        A[seg], G[seg], RF[seg] = a, g, R[:, i]
    absent_f = frozenset(absent)
    bi = init.initialise(t, A, G, RF, buf.rate_hz, absent=absent_f)
    up = frames.mean_up(A["pelvis"]) if "pelvis" not in absent_f else np.array([0.0, 0.0, 1.0])
    M = frames.static_frames(bi.vectors, bi.axes, up, pelvis_right=np.asarray(bi.axes["hip@pelvis"]))
    foot = {}
    for s in ("r", "l"):
        if f"shank_{s}" in absent_f or f"foot_{s}" in absent_f:
            continue
        foot[f"foot_{s}"] = frames.foot_frame(bi.R[f"shank_{s}"], frames.ankle_shank(M, s), bi.R[f"foot_{s}"],
                                              1.0 / buf.rate_hz)
    R_end = np.stack([bi.R[seg][-1] for seg in SEGMENTS])
    return Identified({k: np.asarray(v, float) for k, v in bi.vectors.items()},
                      {k: np.asarray(v, float) for k, v in bi.axes.items()}, up, foot, R_end,
                      R[-1].copy(), absent_f, time.thread_time() - c0, buf.median_bias(),
                      {k: (float(j.rms_m_s2), float(j.axis_ratio)) for k, j in bi.joints.items()})


#: Per IMU: its joint-centre vectors, the axis it turns about, and how its mounting frame is built.
SEGMENT_VECTORS = {
    "pelvis": ("pelvis>hip_r", "pelvis>hip_l"),
    **{f"thigh_{s}": (f"thigh_{s}>hip_{s}", f"thigh_{s}>knee_{s}") for s in "rl"},
    **{f"shank_{s}": (f"shank_{s}>knee_{s}", f"shank_{s}>ankle_{s}") for s in "rl"},
    **{f"foot_{s}": (f"foot_{s}>ankle_{s}",) for s in "rl"},
}
SEGMENT_AXIS = {"pelvis": "hip@pelvis", **{f"thigh_{s}": f"knee_{s}@thigh_{s}" for s in "rl"},
                **{f"shank_{s}": f"knee_{s}@shank_{s}" for s in "rl"},
                **{f"foot_{s}": f"ankle_{s}@foot_{s}" for s in "rl"}}
#: Every static the identification gives that lives in each IMU's frame (replaced on re-calibration).
SEGMENT_AXES = {seg: tuple(n for n in (
    "hip@pelvis", *(f"{j}_{s}@{p}_{s}" for s in "rl" for j, p in
                    (("hip", "thigh"), ("knee", "thigh"), ("knee", "shank"), ("ankle", "shank"),
                     ("ankle", "foot")))) if n.split("@")[1] == seg) for seg in SEGMENTS}


def mounting_frame(seg: str, vectors: dict[str, np.ndarray], axes: dict[str, np.ndarray],
                   pelvis_up: np.ndarray) -> np.ndarray:
    """(3, 3) frame of IMU ``seg`` built from quantities fixed to that IMU (columns in IMU coordinates).

    Pelvis: hip flexion axis and up direction; thigh / shank: knee axis and the direction from the
    distal to the proximal joint centre; foot: ankle axis and the direction to the ankle centre.
    """
    k = np.asarray(axes[SEGMENT_AXIS[seg]], float)
    if seg == "pelvis":
        other = np.asarray(pelvis_up, float)
    elif seg.startswith("foot"):
        other = -np.asarray(vectors[SEGMENT_VECTORS[seg][0]], float)
    else:
        a, b = SEGMENT_VECTORS[seg]
        other = np.asarray(vectors[a], float) - np.asarray(vectors[b], float)
    return frames.frame_axis_master(k, other)


@dataclass
class MountingComparison:
    """Outcome of :func:`compare_mountings`: per IMU, frame rotation (deg) and vector shift (m)."""

    angle_deg: dict[str, float] = field(default_factory=dict)
    shift_m: dict[str, float] = field(default_factory=dict)
    changed: frozenset[str] = frozenset()
    inconclusive: frozenset[str] = frozenset()  #: IMUs whose joints failed the quality gate

    def beyond(self, opts: RecalibrationOptions, fraction: float) -> frozenset[str]:
        """The conclusive IMUs whose frame turned or whose vectors shifted by more than ``fraction``
        of the change thresholds (``max_angle_deg`` of the IMU's kind, ``max_shift_m``)."""
        return frozenset(s for s, a in self.angle_deg.items() if s not in self.inconclusive and (
            a > fraction * opts.max_angle_deg[segment_kind(s)]
            or self.shift_m[s] > fraction * opts.max_shift_m))


#: Joints (``init`` keys) each IMU belongs to.
SEGMENT_JOINTS = {"pelvis": ("hip_r", "hip_l"), **{f"thigh_{s}": (f"hip_{s}", f"knee_{s}") for s in "rl"},
                  **{f"shank_{s}": (f"knee_{s}", f"ankle_{s}") for s in "rl"},
                  **{f"foot_{s}": (f"ankle_{s}",) for s in "rl"}}


def plausible(seg: str, vectors: dict[str, np.ndarray], opts: RecalibrationOptions) -> bool:
    """Whether the joint-centre vectors of IMU ``seg`` are no longer than ``max_vector_m`` allows."""
    return all(float(np.linalg.norm(vectors[n])) <= opts.max_vector_m[segment_kind(seg)]
               for n in SEGMENT_VECTORS[seg])


def segment_kind(seg: str) -> int:
    """Index of an IMU's segment kind in the per-kind options: pelvis 0, thigh 1, shank 2, foot 3."""
    return ("pelvis", "thigh", "shank", "foot").index(seg.split("_")[0])


def quality_ok(new: dict[str, tuple[float, float]], ref: dict[str, tuple[float, float]], joint: str,
               opts: RecalibrationOptions) -> bool:
    """Quality gate of one joint of a re-identification against the reference (see the options)."""
    if joint not in new:
        return False
    if joint not in ref:
        return True
    rms, ratio = new[joint]
    rms0, ratio0 = ref[joint]
    return bool(rms <= opts.max_rms_ratio * rms0 + opts.max_rms_excess_m_s2
                and ratio <= ratio0 + opts.max_hinge_excess)


def compare_mountings(old_vectors: dict, old_axes: dict, old_up: np.ndarray, new: Identified,
                      opts: RecalibrationOptions, segments=SEGMENTS,
                      ref_quality: dict[str, tuple[float, float]] | None = None) -> MountingComparison:
    """Which IMUs' mountings changed between ``old`` statics and re-identified ``new`` ones.

    Only ``segments`` not absent in ``new`` are compared. A segment is *changed* when its mounting
    frame turned by more than its kind's ``max_angle_deg`` or one of its joint-centre vectors moved by more
    than ``max_shift_m`` perpendicular to its flexion axis. With ``ref_quality`` (the reference
    identification's :attr:`Identified.quality`) a segment with a joint outside the quality gate
    is *inconclusive* instead (its figures are still reported).
    """
    out = MountingComparison()
    unsure = set()
    for seg in segments:
        if seg in new.absent:
            continue
        F0 = mounting_frame(seg, old_vectors, old_axes, old_up)
        F1 = mounting_frame(seg, new.vectors, new.axes, new.pelvis_up)
        ang = math.degrees(float(Rotation.from_matrix(F0.T @ F1).magnitude()))
        k = np.asarray(new.axes[SEGMENT_AXIS[seg]], float)
        shift = 0.0
        for n in SEGMENT_VECTORS[seg]:
            d = np.asarray(new.vectors[n], float) - np.asarray(old_vectors[n], float)
            shift = max(shift, float(np.linalg.norm(d - (d @ k) * k)))
        out.angle_deg[seg] = ang
        out.shift_m[seg] = shift
        if not plausible(seg, new.vectors, opts) or (ref_quality is not None and not all(
                quality_ok(new.quality, ref_quality, j, opts) for j in SEGMENT_JOINTS[seg])):
            unsure.add(seg)
    out.inconclusive = frozenset(unsure)
    out.changed = out.beyond(opts, 1.0)
    return out


def quality_score(q: dict[str, tuple[float, float]]) -> float:
    """Scalar quality of an identification (lower is better): mean residual RMS plus mean hinge
    ratio (m/s² and dimensionless, both of order 0.1-1 on walking)."""
    if not q:
        return math.inf
    return float(np.mean([r for r, _ in q.values()]) + np.mean([h for _, h in q.values()]))


__all__ = ["HINGE_AXES", "SEGMENT_AXES", "SEGMENT_AXIS", "SEGMENT_JOINTS", "SEGMENT_VECTORS",
           "DonningDetector", "Identified", "MonitorTrip", "MountingComparison", "RecalibrationOptions",
           "SlipMonitor", "StepBuffer", "compare_mountings", "hinge_terms", "identify", "mounting_frame",
           "plausible", "quality_ok", "quality_score", "segment_kind", "suspects_of"]
