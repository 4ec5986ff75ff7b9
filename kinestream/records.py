"""Plain typed records that cross layer boundaries.

Units are SI (m, s, rad, m/s², rad/s) except where a field name says ``_deg``. Frames follow
``conventions.md``: sensor-frame specific force and angular rate; nav frame z up, arbitrary heading.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np


class SampleFlag(enum.IntFlag):
    """Per-sample condition bits set by drivers and the fusion front end."""

    NONE = 0
    SATURATED = 1  #: the device reported a saturated accelerometer or gyroscope
    INVALID = 2  #: a value was NaN/inf or out of physical range; the sample must not be used
    GAP_BEFORE = 4  #: one or more samples were lost just before this one
    CLOCK_JUMP = 8  #: the device clock jumped (reboot, counter reset); time alignment restarted
    DUPLICATE = 16  #: same counter as the previous sample (repeated message)


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU measurement.

    Attributes:
        segment: segment name from :data:`kinestream.conventions.SEGMENTS`.
        t_device_s: device clock, unwrapped, seconds since that device's first sample.
        t_s: time on the output time base (pelvis clock, s since the first pelvis sample);
            NaN while the device clock is not yet aligned.
        acc_m_s2: specific force in the sensor frame, shape (3,), m/s².
        gyr_rad_s: angular rate of the sensor relative to nav, in the sensor frame, (3,), rad/s.
        seq: device sample counter, unwrapped (monotonic while the device runs).
        flags: :class:`SampleFlag` bits.
    """

    segment: str
    t_device_s: float
    t_s: float
    acc_m_s2: np.ndarray
    gyr_rad_s: np.ndarray
    seq: int
    flags: SampleFlag = SampleFlag.NONE

    @property
    def valid(self) -> bool:
        """True when the sample may be used by fusion and estimation."""
        return not (self.flags & SampleFlag.INVALID)


@dataclass(frozen=True, slots=True)
class OrientationEstimate:
    """Output of the per-IMU orientation filter for one sample.

    Attributes:
        segment: segment name.
        t_s: output time base, s.
        q_wxyz: orientation sensor -> nav, unit quaternion, scalar first, shape (4,).
        gyr_bias_rad_s: estimated gyroscope bias in the sensor frame, (3,), rad/s.
        cov: 6×6 covariance of [attitude error (rad), gyro bias error (rad/s)].
        at_rest: the filter judged the sensor stationary.
    """

    segment: str
    t_s: float
    q_wxyz: np.ndarray
    gyr_bias_rad_s: np.ndarray
    cov: np.ndarray
    at_rest: bool


@dataclass
class GridStep:
    """One step of the common grid (all seven IMUs at one pelvis sample time).

    Attributes:
        t_s: output time, s.
        acc: (7, 3) specific force, IMU frames, m/s² (SEGMENTS order).
        gyr: (7, 3) raw angular rate, IMU frames, rad/s.
        R_fused: (7, 3, 3) streaming fusion orientation IMU→nav (heading arbitrary per IMU).
        gyr_bias: (7, 3) fusion gyro bias, rad/s.
        arrival_s: monotonic time the step became available (for latency figures), s.
        missing: segments without a measurement at this step (silent, or absent from the start):
            their rows are placeholders, never used; the joints they belong to are NaN.
    """

    t_s: float
    acc: np.ndarray
    gyr: np.ndarray
    R_fused: np.ndarray
    gyr_bias: np.ndarray
    arrival_s: float = math.nan
    missing: tuple[str, ...] = ()


class CalibrationState(enum.StrEnum):
    """How far the body model's static variables (IMU→joint vectors, axes) are trusted."""

    NONE = "none"  #: nothing estimated yet: no angles are published
    PROVISIONAL = "provisional"  #: self-calibrated from ordinary movement, weak priors
    CALIBRATED = "calibrated"  #: from a calibration task or a converged self-calibration


@dataclass(frozen=True, slots=True)
class JointAngles:
    """The 18 joint angles of one output time step.

    Attributes:
        t_s: output time base, s.
        angles_deg: (18,) degrees in :data:`kinestream.conventions.ANGLE_COLUMNS` order,
            NaN where a joint is not estimated (never 0 as a stand-in).
        std_deg: (18,) marginal one-sigma uncertainty, degrees (NaN when unknown).
        observable: (18,) bool; False where the DOF is weakly observable at this time
            (e.g. hip rotation during straight walking), so a consumer knows when to trust it.
        stage: ``"live"`` (newest state, low latency) or ``"refined"`` (left the smoothing window).
        calibration: calibration state when the angles were computed.
    """

    t_s: float
    angles_deg: np.ndarray
    std_deg: np.ndarray = field(default_factory=lambda: np.full(18, np.nan))
    observable: np.ndarray = field(default_factory=lambda: np.ones(18, dtype=bool))
    stage: str = "refined"
    calibration: CalibrationState = CalibrationState.CALIBRATED
