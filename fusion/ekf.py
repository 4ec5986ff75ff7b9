"""Per-IMU orientation filter: an error-state (multiplicative) EKF on filterpy, no magnetometer.

Nominal state: orientation ``q`` (sensor → nav, unit quaternion, scalar first) and gyroscope bias ``b``
(sensor frame, rad/s). Error state ``x = [δθ, δb, s]`` (8,), held in a :class:`filterpy.kalman.KalmanFilter`
(``kf.x``, ``kf.P``, ``kf.F``, ``kf.Q``, ``kf.H``, ``kf.R``):

* ``δθ`` (rad) is a nav-frame (left) rotation error, ``R_true = Exp(δθ) · R(q)``; its x/y components are
  inclination, its z component is heading (unobservable without a magnetometer, a gauge);
* ``δb = b_true − b`` (rad/s);
* ``s`` (2, ≈ rad) is the lag of the gravity low-pass: ``s = H_t δθ − lowpass(H_t δθ)`` with
  ``H_t = [[0,−1,0], [1,0,0]]`` (how a tilt error shows in the horizontal gravity direction). The
  low-pass measures the tilt error as it was over the last ``acc_lp_tau_s``, not as it is; taking it for
  the current one (a white measurement of ``δθ``) put the Kalman gain's own lag on top of the
  low-pass's after every turn.

Every valid sample integrates the bias-corrected gyroscope in closed form (``q ← q ⊗ exp(½ ω dt)``, ``ω``
the mean of the rates at both ends of the interval unless ``gyr_midpoint`` is False). Every
``update_period_s`` of sensor time the filter

1. propagates the covariance, ``F = [[I, −∫R dt, 0], [0, I, 0], [0, −H_t ∫R dt, β I]]`` (the integral by
   the trapezoid rule over the period; ``β`` the product of the low-pass's ``1 − k`` over the period: the
   lag follows every change of the tilt error and decays as the low-pass catches up), attitude noise
   ``σ_g² T + (σ_s φ)²`` (``φ`` the angle turned in the period, ``σ_s`` the gyroscope scale-factor error)
   entering ``δθ`` and ``s`` alike, bias noise ``σ_b² T``;
2. at rest, measures with the period's plain means instead: the mean rate ``ω̄ − b = δb`` (this is what
   locks the bias; a period's mean rate is used once the rest has lasted ``rest_tau_s`` beyond it, since
   the detector takes the slow onset of a turn for rest that long) and the mean of ``R(q) a / g``, whose
   horizontal components are ``H_t δθ``, the current tilt error without the low-pass's lag (nothing
   accelerates at rest);
3. while moving, applies the gravity update: the accelerometer rotated into the nav frame is low-passed
   (``acc_lp_tau_s``; the filter state turns with each correction) and scaled by 1/g but not normalised, so
   it stays linear
   in the linear acceleration, which then averages out: ``m = lowpass(R(q) a) / g ≈ e_z +
   lowpass(e_z × δθ)``, so ``[m_x, m_y] = H_t δθ − s = H x`` with ``H = [H_t, 0, −I]``. The noise is
   inflated while the motion intensity (a slow low-pass, ``acc_dev_tau_s``, of ``|‖a‖ − g|``) exceeds
   ``acc_dev_deadzone_m_s2``, and with the horizontal velocity swing ``u`` (leaky integral of
   ``R(q) a`` minus the low-pass): the low-pass's error is about ``u / tau``, so its slow part sets a
   white-equivalent variance ``acc_motion_gain · 2 τ_m / T · (u / (tau g))²`` (capped; less what the
   uncertainty of the bias about the horizontal nav axes, the part that tilts, explains); samples with
   ``|‖a‖ − g|`` above ``acc_reject_m_s2`` are left out (off by
   default). Weights that follow each sample's deviation would bias the average of an oscillating
   acceleration, hence the slow intensity. Shocks are gated out instead: a sample whose linear
   acceleration ``‖R(q) a − g e_z‖`` exceeds ``acc_gate_sigma`` times its own winsorised running RMS
   (time constant ``acc_gate_tau_s``, floor ``acc_gate_floor_m_s2``) enters neither the low-pass nor the
   velocity swing (counted in :attr:`OrientationFilter.acc_gated`). A tap rings for a few samples of up
   to ~15 g whose sampled sum is no velocity change; motion raises the running RMS and passes;
4. injects ``δθ`` and ``δb`` into ``q`` and ``b`` and resets them to zero (``s`` has no nominal part and
   keeps its estimate; it is zero and certain whenever the low-pass (re)starts). The heading component
   of ``δθ`` is a consider state: no measurement observes it, so it is never injected (its variance
   only grows); otherwise its correlation with the bias would turn the heading by a jump whenever the
   bias is learnt (at the onset of rest), and the output orientation must be continuous for its users.

Samples flagged INVALID or SATURATED, non-finite, saturated by the configured ranges or not later than the
previous sample are rejected (counted in :attr:`OrientationFilter.rejected`) and leave the state untouched.
Intervals longer than ``max_dt_s`` are gaps (counted in :attr:`OrientationFilter.gaps`): they are not
integrated, the attitude covariance grows with ``gap_rate_std_rad_s``, and a gap long enough to lose the
inclination re-initialises it from the accelerometer (heading kept).
"""

from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

from kinestream.fusion.params import FusionParams
from kinestream.records import OrientationEstimate, SampleFlag

log = logging.getLogger(__name__)

_REJECT_FLAGS = int(SampleFlag.INVALID | SampleFlag.SATURATED)
#: horizontal components of e_z × δθ: how a nav-frame attitude error shows in the gravity direction
_H_TILT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
_DIM = 8
_S = slice(6, 8)  # the low-pass lag state
_H_GRAVITY = np.hstack([_H_TILT, np.zeros((2, 3)), -np.eye(2)])
_H_BIAS = np.hstack([np.zeros((3, 3)), np.eye(3), np.zeros((3, 2))])
#: at rest: the period's plain mean of R(q) a measures the current tilt (no lag), the period's mean rate
#: the bias
_H_REST = np.vstack([np.hstack([_H_TILT, np.zeros((2, 5))]), _H_BIAS])
_NAN_Q = np.full(4, np.nan)
_NAN_B = np.full(3, np.nan)
_NAN_P = np.full((6, 6), np.nan)
_EYE2 = np.eye(2)
_EYE3 = np.eye(3)
_EYE = np.eye(_DIM)
# attitude noise enters the attitude error and, through it, the lag state the same way
_Q_ATT = np.zeros((_DIM, _DIM))
_Q_ATT[0:3, 0:3] = np.eye(3)
_Q_ATT[_S, 0:3] = _H_TILT
_Q_ATT[0:3, _S] = _H_TILT.T
_Q_ATT[_S, _S] = np.eye(2)
_Q_BIAS = np.diag([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0])
_ZERO = np.zeros(_DIM)


@dataclass(frozen=True, slots=True)
class StepRecord:
    """One covariance step of :class:`OrientationFilter`, as recorded in ``history``.

    Attributes:
        k: index (0-based, counting every sample offered, rejected ones included) of the sample whose
            state the step belongs to.
        t_s: that sample's time, s.
        F: error-state transition (8, 8) from the previous record to this one; None means identity
            (initialisation, gap).
        P_prior: error covariance after the prediction, before the measurements, (8, 8).
        P_post: error covariance after the measurements, (8, 8).
        x: change of the error-state estimate made by the measurements of this step, (8,): nav-frame
            rotation vector (rad) and bias (rad/s) injected into the nominal state (the nominal after the
            step is the one before it corrected by ``x[:6]``), and the change of the low-pass lag.
    """

    k: int
    t_s: float
    F: np.ndarray | None
    P_prior: np.ndarray
    P_post: np.ndarray
    x: np.ndarray


def _quat_rotvec(q: tuple[float, ...]) -> tuple[float, float, float]:
    """Rotation vector (rad) of a unit quaternion (w, x, y, z), the short way round."""
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    vn = math.sqrt(x * x + y * y + z * z)
    if vn < 1e-12:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    s = 2.0 * math.atan2(vn, w) / vn
    return (s * x, s * y, s * z)


def _inv_small(S: np.ndarray) -> np.ndarray:
    """Inverse for filterpy's ``KalmanFilter.inv``: closed form for 2×2 innovations, numpy otherwise."""
    if S.shape == (2, 2):
        a, b, c, d = S[0, 0], S[0, 1], S[1, 0], S[1, 1]
        det = a * d - b * c
        return np.array([[d, -b], [-c, a]]) / det
    return np.linalg.inv(S)


def quat_mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    """Hamilton product ``a ⊗ b`` of two scalar-first quaternions given as 4-tuples."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_from_rotvec(vx: float, vy: float, vz: float) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of the rotation vector ``v`` (axis · angle, rad)."""
    n = math.sqrt(vx * vx + vy * vy + vz * vz)
    if n < 1e-12:
        return (1.0, 0.5 * vx, 0.5 * vy, 0.5 * vz)
    s = math.sin(0.5 * n) / n
    return (math.cos(0.5 * n), s * vx, s * vy, s * vz)


def quat_to_matrix(q: tuple[float, ...]) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion (w, x, y, z); maps sensor vectors to nav."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_between(ux: float, uy: float, uz: float, vx: float, vy: float, vz: float):
    """Smallest rotation (w, x, y, z) taking the unit vector ``u`` onto the unit vector ``v``."""
    cx, cy, cz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    d = ux * vx + uy * vy + uz * vz
    if d < -0.999999:  # opposite: any axis perpendicular to u
        px, py, pz = (1.0, 0.0, 0.0) if abs(ux) < 0.9 else (0.0, 1.0, 0.0)
        ax, ay, az = uy * pz - uz * py, uz * px - ux * pz, ux * py - uy * px
        n = math.sqrt(ax * ax + ay * ay + az * az)
        return (0.0, ax / n, ay / n, az / n)
    w = 1.0 + d
    n = math.sqrt(w * w + cx * cx + cy * cy + cz * cz)
    return (w / n, cx / n, cy / n, cz / n)


class OrientationFilter:
    """Error-state EKF for one IMU: attitude error + gyroscope bias, gravity updates, rest detection.

    Args:
        params: tuning (:class:`FusionParams`); defaults when None.
        segment: segment name copied into every :class:`OrientationEstimate` ('' when unknown).

    Attributes:
        kf: the filterpy ``KalmanFilter(dim_x=8, dim_z=2)`` holding the error state ``x`` (8, 1) and its
            covariance ``P`` (8, 8) of [attitude error (rad, nav frame), bias error (rad/s), low-pass lag
            (≈ rad)], and the last ``F``, ``Q``, ``H``, ``R`` used.
        history: None (default), or a list to which every covariance step appends a
            :class:`StepRecord` (what the fixed-interval smoother in :func:`kinestream.fusion.batch.run_batch`
            needs); recording does not change any result.
        rejected: number of samples rejected (invalid, saturated, non-finite, time not increasing).
        gaps: number of intervals longer than ``params.max_dt_s`` that were not integrated.
        acc_gated: number of accepted samples whose accelerometer reading the shock gate kept out of the
            gravity measurement (their gyroscope reading is integrated as usual).
        at_rest: the rest detector's current decision.
        initialized: a first valid sample has set the inclination.
    """

    def __init__(self, params: FusionParams | None = None, segment: str = "") -> None:
        self.params = params if params is not None else FusionParams()
        self.segment = segment
        self.kf = KalmanFilter(dim_x=_DIM, dim_z=2)
        self.kf.H = _H_GRAVITY.copy()
        self.kf.inv = _inv_small
        self.rejected = 0
        self.gaps = 0
        self.acc_gated = 0
        self.history: list[StepRecord] | None = None
        self._calls = 0  # samples offered so far (index of the next one)
        self._k = -1  # index of the last accepted sample
        self.reset()

    # ------------------------------------------------------------------ state access
    def reset(self) -> None:
        """Forget the state (the counters are kept); the next valid sample initialises the filter."""
        p = self.params
        self.initialized = False
        self.at_rest = False
        self._t = math.nan
        self._q = (1.0, 0.0, 0.0, 0.0)
        self._b = (0.0, 0.0, 0.0)
        self.kf.x = np.zeros((_DIM, 1))
        self.kf.P = np.diag(
            [p.init_att_std_rad**2] * 2 + [p.init_heading_std_rad**2] + [p.init_bias_std_rad_s**2] * 3
            + [0.0, 0.0]
        )
        self._lp_ready = False
        self._lp = [0.0] * 6  # low-pass gyro (3) and accelerometer (3) of the rest detector
        self._rest_time = 0.0
        # mean rates (rad/s) of the periods at rest not yet old enough to measure the bias, with their times
        self._rest_rates: collections.deque[tuple[float, tuple[float, float, float]]] = collections.deque()
        self._gate_s2 = None  # running mean of ‖R(q) a − g e_z‖² for the shock gate, m²/s⁴
        self._intensity = 0.0  # low-pass mean |‖a‖ − g|, m/s²
        self._vlp = [0.0, 0.0, 0.0]  # low-pass of R(q) a in the nav frame, m/s²
        self._vlp_ready = False
        self._vlp_age = 0.0
        self._u = [0.0, 0.0, 0.0, 0.0]  # horizontal velocity swing (2) and its low-pass (2), m/s
        self._u2 = 0.0  # low-pass of |u_lp|², m²/s²
        self._gprev = None  # previous accepted gyroscope sample (midpoint integration), rad/s
        self._clear_period()

    def set_state(self, t_s: float, q_wxyz, gyr_bias_rad_s, cov: np.ndarray | None = None) -> None:
        """Start from a known state at time ``t_s`` (s): orientation sensor → nav (w, x, y, z), gyroscope
        bias (rad/s, sensor frame) and optionally the 6×6 error covariance (default: initial values)."""
        self.reset()
        q = np.asarray(q_wxyz, dtype=float)
        q = q / np.linalg.norm(q)
        self._q = tuple(q.tolist())
        self._b = tuple(np.asarray(gyr_bias_rad_s, dtype=float).tolist())
        if cov is not None:
            P = np.zeros((_DIM, _DIM))
            P[0:6, 0:6] = cov
            self.kf.P = P
        self._t = float(t_s)
        self.initialized = True
        self._R0 = quat_to_matrix(self._q)
        self._record(None, self.kf.P, self.kf.P, None)

    @property
    def q_wxyz(self) -> np.ndarray:
        """Current orientation sensor → nav, (4,) scalar first (NaN before initialisation)."""
        return np.array(self._q) if self.initialized else _NAN_Q.copy()

    @property
    def gyr_bias_rad_s(self) -> np.ndarray:
        """Current gyroscope bias estimate, sensor frame, (3,) rad/s (NaN before initialisation)."""
        return np.array(self._b) if self.initialized else _NAN_B.copy()

    @property
    def P(self) -> np.ndarray:
        """Error covariance (6, 6): attitude error (rad, nav frame), bias error (rad/s)."""
        return self.kf.P[0:6, 0:6]

    # ------------------------------------------------------------------ public update
    def update(self, t_s: float, acc_m_s2, gyr_rad_s, flags: int = 0) -> OrientationEstimate:
        """Process one sample and return the estimate after it.

        Args:
            t_s: sample time, s (any monotonic clock; only differences are used).
            acc_m_s2: specific force in the sensor frame, (3,), m/s².
            gyr_rad_s: angular rate in the sensor frame, (3,), rad/s.
            flags: :class:`kinestream.records.SampleFlag` bits; INVALID/SATURATED samples are rejected.

        Returns:
            :class:`OrientationEstimate` (q sensor → nav scalar first, bias rad/s, 6×6 covariance,
            rest flag). Before the first valid sample its arrays are NaN.
        """
        try:
            a0, a1, a2 = acc_m_s2.tolist() if isinstance(acc_m_s2, np.ndarray) else map(float, acc_m_s2)
            w0, w1, w2 = gyr_rad_s.tolist() if isinstance(gyr_rad_s, np.ndarray) else map(float, gyr_rad_s)
            t = float(t_s)
        except (TypeError, ValueError):
            a0 = a1 = a2 = w0 = w1 = w2 = t = math.nan
        self.step(t, a0, a1, a2, w0, w1, w2, int(flags))
        if not self.initialized:
            return OrientationEstimate(self.segment, t, _NAN_Q.copy(), _NAN_B.copy(), _NAN_P.copy(), False)
        return OrientationEstimate(
            self.segment, t, np.array(self._q), np.array(self._b), self.P.copy(), self.at_rest
        )

    # ------------------------------------------------------------------ core (shared with run_batch)
    def step(self, t: float, ax: float, ay: float, az: float, gx: float, gy: float, gz: float,
             flags: int = 0) -> bool:
        """Process one sample given as plain floats (SI units, sensor frame); the core of :meth:`update`
        and :func:`kinestream.fusion.batch.run_batch`. Returns False when the sample was rejected."""
        p = self.params
        k = self._calls
        self._calls = k + 1
        s = t + ax + ay + az + gx + gy + gz
        if (
            flags & _REJECT_FLAGS
            or not math.isfinite(s)
            or max(abs(ax), abs(ay), abs(az)) >= p.acc_saturation_m_s2
            or max(abs(gx), abs(gy), abs(gz)) >= p.gyr_saturation_rad_s
        ):
            self.rejected += 1
            return False
        if not self.initialized:
            self._k = k
            self._initialize(t, ax, ay, az)
            dt = 0.0
        else:
            dt = t - self._t
            if not dt > 0.0:
                self.rejected += 1
                return False
            if dt > p.max_dt_s:
                self._gap(t, k, dt, ax, ay, az)
            else:
                bx, by, bz = self._b
                gp = self._gprev
                if gp is not None:  # mean of the rates at both ends of the interval
                    wx, wy, wz = 0.5 * (gx + gp[0]) - bx, 0.5 * (gy + gp[1]) - by, 0.5 * (gz + gp[2]) - bz
                else:
                    wx, wy, wz = gx - bx, gy - by, gz - bz
                n = math.sqrt(wx * wx + wy * wy + wz * wz)
                if n > 1e-15:
                    h = 0.5 * n * dt
                    sn = math.sin(h) / n
                    c = math.cos(h)
                    qw, qx, qy, qz = self._q
                    dx, dy, dz = sn * wx, sn * wy, sn * wz
                    self._q = (
                        qw * c - qx * dx - qy * dy - qz * dz,
                        qw * dx + qx * c + qy * dz - qz * dy,
                        qw * dy - qx * dz + qy * c + qz * dx,
                        qw * dz + qx * dy - qy * dx + qz * c,
                    )
                    self._rot += n * dt
                self._T += dt
            self._t = t
            self._k = k
        if p.gyr_midpoint:
            self._gprev = (gx, gy, gz)
        gs = self._gyr_sum
        gs[0] += gx
        gs[1] += gy
        gs[2] += gz
        self._n_gyr += 1

        # rest detector: deviations from first-order low-pass filters, held for rest_min_s
        lp = self._lp
        if not self._lp_ready:
            lp[:] = [gx, gy, gz, ax, ay, az]
            self._lp_ready = True
        else:
            k = dt / (p.rest_tau_s + dt)
            lp[0] += k * (gx - lp[0])
            lp[1] += k * (gy - lp[1])
            lp[2] += k * (gz - lp[2])
            lp[3] += k * (ax - lp[3])
            lp[4] += k * (ay - lp[4])
            lp[5] += k * (az - lp[5])
        dg = (gx - lp[0]) ** 2 + (gy - lp[1]) ** 2 + (gz - lp[2]) ** 2
        da = (ax - lp[3]) ** 2 + (ay - lp[4]) ** 2 + (az - lp[5]) ** 2
        ng = lp[0] * lp[0] + lp[1] * lp[1] + lp[2] * lp[2]
        if dg < p.rest_gyr_dev_rad_s**2 and da < p.rest_acc_dev_m_s2**2 and ng < p.rest_gyr_max_rad_s**2:
            self._rest_time += dt
        else:
            self._rest_time = 0.0
        self.at_rest = self._rest_time >= p.rest_min_s

        # gravity: accumulate the accelerometer rotated into the nav frame
        anorm = math.sqrt(ax * ax + ay * ay + az * az)
        dev = abs(anorm - p.gravity_m_s2)
        qw, qx, qy, qz = self._q
        # v = R(q) a, via t = 2 q_vec × a; v = a + w t + q_vec × t
        tx = 2.0 * (qy * az - qz * ay)
        ty = 2.0 * (qz * ax - qx * az)
        tz = 2.0 * (qx * ay - qy * ax)
        vx = ax + qw * tx + qy * tz - qz * ty
        vy = ay + qw * ty + qz * tx - qx * tz
        vz = az + qw * tz + qx * ty - qy * tx
        # shock gate on the linear acceleration v − g e_z: a sample far outside its running spread (a
        # tap or knock rings for a few samples; sampled, its integral is not a velocity change)
        gated = False
        if p.acc_gate_sigma > 0.0:
            d2 = vx * vx + vy * vy + (vz - p.gravity_m_s2) ** 2
            if self._gate_s2 is None:
                self._gate_s2 = d2
            else:
                # winsorised running mean: a gated sample enters at the threshold, so a burst cannot
                # inflate the spread it is judged against, while a new level of motion is accepted
                # after some tens of milliseconds
                thr = p.acc_gate_sigma**2 * (self._gate_s2 + p.acc_gate_floor_m_s2**2)
                gated = d2 > thr
                self._gate_s2 += dt / (p.acc_gate_tau_s + dt) * (min(d2, thr) - self._gate_s2)
                if gated:
                    self.acc_gated += 1
                    # the shock shakes the gyroscope too: its rate over this interval is uncertain
                    # (a gap is not integrated and inflates the covariance by itself)
                    self._shock_var += (p.acc_gate_gyr_std_rad_s * min(dt, p.max_dt_s)) ** 2
        if dev < p.acc_reject_m_s2 and not gated:
            acc = self._acc
            acc[0] += vx
            acc[1] += vy
            acc[2] += vz
            acc[3] += dev
            self._n_acc += 1
            if p.acc_lp_tau_s > 0.0:
                v = self._vlp
                if self._vlp_ready:
                    # running mean while younger than tau (warm start), first-order low-pass after
                    self._vlp_age += dt
                    k = dt / (min(self._vlp_age, p.acc_lp_tau_s) + 1e-12)
                    self._beta *= 1.0 - k
                    v[0] += k * (vx - v[0])
                    v[1] += k * (vy - v[1])
                    v[2] += k * (vz - v[2])
                    if p.acc_motion_gain > 0.0:
                        # horizontal velocity swing u (m/s): leaky integral of R(q) a − low-pass, whose
                        # slow part (acc_motion_tau_s) sets the low-pass's error, about u / tau
                        u = self._u
                        kt = dt / p.acc_lp_tau_s
                        u[0] += (vx - v[0]) * dt - kt * u[0]
                        u[1] += (vy - v[1]) * dt - kt * u[1]
                        ks = dt / (p.acc_motion_tau_s + dt)
                        u[2] += ks * (u[0] - u[2])
                        u[3] += ks * (u[1] - u[3])
                        self._u2 += kt * (u[2] * u[2] + u[3] * u[3] - self._u2)
                else:
                    v[:] = [vx, vy, vz]
                    self._vlp_ready = True
                    self._vlp_age = 0.0
                    self._restart_lag()
        if self._T >= p.update_period_s - 1e-9:  # tolerance: a period of k equal steps closes on step k
            self._covariance_step()
        return True

    # ------------------------------------------------------------------ internals
    def _restart_lag(self) -> None:
        """A low-pass (re)started from the sample in hand lags the attitude error by nothing: the lag state
        is zero and certain."""
        P = self.kf.P.copy()
        P[_S, :] = 0.0
        P[:, _S] = 0.0
        self.kf.P = P
        x = self.kf.x.copy()
        x[_S] = 0.0
        self.kf.x = x

    def _clear_period(self) -> None:
        self._T = 0.0
        self._rot = 0.0  # angle turned in this period, rad
        self._beta = 1.0  # product of (1 − k) of the low-pass steps of this period
        self._shock_var = 0.0  # attitude variance added by the shocks of this period, rad²
        self._acc = [0.0, 0.0, 0.0, 0.0]  # Σ R a (3, m/s²) and Σ |‖a‖ − g| (m/s²)
        self._n_acc = 0
        self._gyr_sum = [0.0, 0.0, 0.0]  # Σ ω of the accepted samples of this period, rad/s
        self._n_gyr = 0

    def _initialize(self, t: float, ax: float, ay: float, az: float) -> None:
        n = math.sqrt(ax * ax + ay * ay + az * az)
        if n > 0.5 * self.params.gravity_m_s2:
            self._q = quat_between(ax / n, ay / n, az / n, 0.0, 0.0, 1.0)
        else:
            log.warning("orientation filter %r: first accelerometer reading %.2f m/s² is far from gravity; "
                        "starting level", self.segment, n)
            self._q = (1.0, 0.0, 0.0, 0.0)
        self._t = t
        self.initialized = True
        self._R0 = quat_to_matrix(self._q)
        self._clear_period()
        self._record(None, self.kf.P, self.kf.P, None)

    def _record(self, F: np.ndarray | None, P_prior: np.ndarray, P_post: np.ndarray,
                x: np.ndarray | None) -> None:
        if self.history is not None:
            self.history.append(StepRecord(self._k, self._t, F, P_prior, P_post,
                                           _ZERO if x is None else x.reshape(_DIM).copy()))

    def _gap(self, t: float, k: int, dt: float, ax: float, ay: float, az: float) -> None:
        """An interval too long to integrate: close the running period, inflate the attitude covariance
        and, when the inclination is lost, re-level from this accelerometer sample keeping the heading."""
        p = self.params
        self.gaps += 1
        log.debug("orientation filter %r: gap of %.3f s", self.segment, dt)
        if self._T > 0.0:
            self._covariance_step()
        var = min((p.gap_rate_std_rad_s * dt) ** 2, math.pi**2)
        P = P_prior = self.kf.P + np.diag([var, var, var, 0.0, 0.0, 0.0, 0.0, 0.0])
        n = math.sqrt(ax * ax + ay * ay + az * az)
        if var > p.init_att_std_rad**2 and abs(n - p.gravity_m_s2) < p.acc_reject_m_s2:
            # re-level: smallest nav-frame rotation taking the measured up direction onto e_z
            R = quat_to_matrix(self._q)
            up = R @ np.array([ax, ay, az]) / n
            corr = quat_between(float(up[0]), float(up[1]), float(up[2]), 0.0, 0.0, 1.0)
            q = quat_mul(corr, self._q)
            qn = math.sqrt(sum(c * c for c in q))
            self._q = tuple(c / qn for c in q)
            P = P.copy()
            P[0:2, :] = 0.0
            P[:, 0:2] = 0.0
            P[0, 0] = P[1, 1] = p.init_att_std_rad**2
        # the low-pass restarts from this sample, which carries no lag
        s_prev = self.kf.x[_S, 0].copy()
        self.kf.P = P
        self._restart_lag()
        self._t = t
        self._k = k
        if self.history is not None:
            x = np.zeros(_DIM)
            if P is not P_prior:
                x[0:3] = _quat_rotvec(corr)
            x[_S] = -s_prev
            self._record(None, P_prior, self.kf.P, x)
        self._rest_time = 0.0
        self._vlp_ready = False
        self._R0 = quat_to_matrix(self._q)
        self._clear_period()

    def _covariance_step(self) -> None:
        p = self.params
        kf = self.kf
        T = self._T
        R1 = quat_to_matrix(self._q)
        F = _EYE.copy()
        F[0:3, 3:6] = (-0.5 * T) * (self._R0 + R1)
        F[_S, 3:6] = _H_TILT @ F[0:3, 3:6]
        # the lag s = H δθ − lowpass(H δθ) follows the attitude error and decays with the low-pass (a plain
        # mean per period lags by nothing once the period is over)
        F[6, 6] = F[7, 7] = self._beta if p.acc_lp_tau_s > 0.0 else 0.0
        sb = p.bias_walk_rad_s2
        q_att = p.gyr_noise_rad_s**2 * T + self._shock_var + (p.gyr_scale_std * self._rot) ** 2
        kf.predict(F=F, Q=_Q_ATT * q_att + _Q_BIAS * (sb * sb * T))
        P_prior = kf.P
        s_prior = kf.x[_S, 0].copy()
        rest = self.at_rest and self._n_gyr > 0
        zg = None
        if self._n_acc > 0:
            acc = self._acc
            inv_n = 1.0 / self._n_acc
            g = p.gravity_m_s2
            # motion intensity: slow low-pass of the mean |‖a‖ − g|, so the weights do not follow the
            # phase of an oscillating acceleration (which would bias the average)
            k = T / (p.acc_dev_tau_s + T)
            self._intensity += k * (acc[3] * inv_n - self._intensity)
            if rest or p.acc_lp_tau_s <= 0.0:
                zg = (acc[0] * inv_n / g, acc[1] * inv_n / g)
            else:
                zg = (self._vlp[0] / g, self._vlp[1] / g)
        if rest:
            # at rest the period's plain means need no low-pass: the mean of R(q) a measures the current
            # tilt, without the low-pass's lag, and the mean rate the bias, ω̄ − b = δb. Consecutive
            # period means are independent measurements; the rest detector's low-pass (0.5 s) is not,
            # and taken once per period it counted the same samples some 25 times over. The detector
            # sees a slow onset of motion only about rest_tau_s late, so a period's mean rate measures the
            # bias once the rest has lasted rest_tau_s beyond it (the rates of a turn that had begun
            # would otherwise be learnt as bias, and in motion the bias is learnt back slowly).
            inv = 1.0 / self._n_gyr
            gs = self._gyr_sum
            rates = self._rest_rates
            rates.append((self._t, (gs[0] * inv, gs[1] * inv, gs[2] * inv)))
            zb = None
            if self._t - rates[0][0] >= p.rest_tau_s - 1e-9:
                w, b = rates.popleft()[1], self._b
                zb = [w[0] - b[0], w[1] - b[1], w[2] - b[2]]
            rb = p.rest_bias_std_rad_s**2
            ra = p.acc_dir_std_rest**2
            if zg is not None and zb is not None:
                z = np.array([[zg[0]], [zg[1]], [zb[0]], [zb[1]], [zb[2]]])
                kf.update(z, R=np.diag([ra, ra, rb, rb, rb]), H=_H_REST)
            elif zb is not None:
                kf.update(np.array(zb).reshape(3, 1), R=_EYE3 * rb, H=_H_BIAS)
            elif zg is not None:
                kf.update(np.array([[zg[0]], [zg[1]]]), R=_EYE2 * ra, H=_H_REST[0:2])
        else:
            self._rest_rates.clear()
        if not rest and zg is not None:
            sd = p.acc_dir_std
            dev = self._intensity - p.acc_dev_deadzone_m_s2
            var = sd * sd + (p.acc_dev_gain * dev / g) ** 2 if dev > 0.0 else sd * sd
            if p.acc_motion_gain > 0.0 and p.acc_lp_tau_s > 0.0:
                # the low-pass's error is about u / tau (rad once divided by g), correlated over
                # acc_motion_tau_s: its white-equivalent variance per update of length T is 2 tau_m / T
                # times its variance. A drifting attitude also feeds u (≈ tau² g · rate error): what the
                # bias uncertainty can explain is discounted, or an unknown bias would keep the noise up
                # and so stay unlearned; only the bias about the horizontal nav axes tilts the attitude
                # (about the vertical it turns the heading and feeds no u). The cap bounds how far the
                # gyroscope alone is trusted.
                Rb = R1 @ kf.P[3:6, 3:6] @ R1.T
                tg = p.acc_lp_tau_s * g
                u2 = self._u2 - (p.acc_lp_tau_s * tg) ** 2 * (Rb[0, 0] + Rb[1, 1])
                if u2 > 0.0:
                    var += min(p.acc_motion_gain * 2.0 * p.acc_motion_tau_s / T * u2 / (tg * tg),
                               p.acc_motion_cap * sd * sd)
            if p.acc_lp_tau_s > 0.0 and self._vlp_age < p.acc_lp_tau_s:
                var *= p.acc_lp_tau_s / max(self._vlp_age, T)  # a young low-pass has averaged less
            kf.R = _EYE2 * var
            kf.update(np.array([[zg[0]], [zg[1]]]))
        x = kf.x
        if x[2, 0] != 0.0:
            # heading is a consider state (Schmidt): no measurement observes it, only its correlation
            # with the bias would move it, as a jump (tens of degrees at the onset of rest after a
            # minute of unknown vertical bias) that downstream users of the orientation cannot tell from
            # motion. Its correction is dropped and its variance kept; the standard update of the cross
            # covariances is already the consider-state one.
            x[2, 0] = 0.0
            P = kf.P.copy()
            P[2, 2] = P_prior[2, 2]
            kf.P = P
        if self.history is not None:
            x_rec = x.copy()  # what this update changed: the whole error state, the lag's change
            x_rec[_S, 0] -= s_prior
            self._record(F, P_prior, kf.P, x_rec)
        if x[0:6].any():
            dq = quat_from_rotvec(float(x[0, 0]), float(x[1, 0]), float(x[2, 0]))
            q = quat_mul(dq, self._q)
            if self._vlp_ready:  # the low-passed nav-frame accelerations turn with the correction
                v = self._vlp
                dw, dx, dy, dz = dq
                tx, ty = 2.0 * (dy * v[2] - dz * v[1]), 2.0 * (dz * v[0] - dx * v[2])
                tz = 2.0 * (dx * v[1] - dy * v[0])
                v[:] = [v[0] + dw * tx + dy * tz - dz * ty, v[1] + dw * ty + dz * tx - dx * tz,
                        v[2] + dw * tz + dx * ty - dy * tx]
            b = self._b
            self._b = (b[0] + float(x[3, 0]), b[1] + float(x[4, 0]), b[2] + float(x[5, 0]))
            x[0:6] = 0.0  # the lag is a state of its own, not a correction of the nominal one: it stays
        else:
            q = self._q
        qn = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        self._q = (q[0] / qn, q[1] / qn, q[2] / qn, q[3] / qn)
        self._R0 = quat_to_matrix(self._q)
        self._clear_period()
