"""Tuning of the per-IMU orientation filter: every parameter in one dataclass with documented defaults.

Units are SI (s, rad, rad/s, m/s²). Noise densities are one-sigma values; "per update" values refer to
one covariance/gravity step, which runs every ``update_period_s`` of sensor time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from kinestream.conventions import GRAVITY


@dataclass(frozen=True, slots=True)
class FusionParams:
    """Parameters of :class:`kinestream.fusion.ekf.OrientationFilter`.

    Attributes:
        gravity_m_s2: magnitude of gravity used to judge accelerometer readings, m/s².
        update_period_s: sensor time between covariance propagations and gravity updates, s. The
            quaternion is integrated at every sample (closed form).
        gyr_midpoint: True: the rate over a sample interval is the mean of the two samples bounding it
            (second-order accurate for gyroscopes that sample the instantaneous rate, like the simulator's,
            and symmetric under time reversal for the smoother). False: the rate of the sample that
            closes the interval (for gyroscopes that report the mean rate since the previous sample).
        gyr_noise_rad_s: gyroscope white-noise density, rad/s/√Hz (angle random walk).
        gyr_scale_std: one-sigma scale-factor and misalignment error of the gyroscope, dimensionless: each
            update period adds ``(gyr_scale_std · φ)²`` rad² to the attitude variance, φ the angle turned in
            it (rad). 0.5 % is a MEMS gyroscope's typical scale-factor tolerance. A fast turn thus widens
            the attitude uncertainty, and with it the lag the gravity low-pass is known to have (see
            ``acc_lp_tau_s``), so the filter re-levels sooner after it.
        bias_walk_rad_s2: gyroscope bias random-walk density, rad/s²/√Hz, the same at rest and in motion (the
            bias does not know whether the sensor moves; a smaller density at rest made sense only while the
            rest measurement was the detector's low-pass, taken once per period, which overstated itself).
        acc_dir_std: one-sigma noise per update of the horizontal components of the gravity measurement
            ``lowpass(R(q) a) / g`` while moving (dimensionless, ≈ rad), beyond the low-pass's lag, which the
            filter models as a state. Larger values make the inclination follow the gyroscope longer.
        acc_dir_std_rest: one-sigma noise per update of the horizontal components of the gravity
            measurement at rest, where it is the period's plain mean of ``R(q) a / g`` (at rest there is no
            linear acceleration to average out, so the current tilt is measured without the low-pass's lag).
        acc_lp_tau_s: time constant of the nav-frame low-pass of ``R(q) a`` that forms the gravity
            measurement, s; its state turns with every attitude correction. Linear accelerations
            average out over it (velocity stays bounded). The low-pass also lags the attitude error: it
            measures ``lowpass(e_z × δθ)``, not ``e_z × δθ``, and the filter carries the difference (the
            lag) as a state of its own, fed by the same gyroscope noise as the attitude and decaying with
            the low-pass, instead of taking the low-pass for the current attitude. 0 uses the plain mean
            over each update period (no lag state dynamics).
            3 s: a 2 s low-pass lowers the filter's own inclination error on the simulator and most
            BROAD trials, but the body model downstream is worse with it (streaming self-calibration,
            relative RMSE on s01/s02 treadmill: hip rotation 4.7/4.3° at 3 s vs 7.9/8.2° at 2 s,
            ankle 0.64/0.87 vs 0.72/1.12°), so the default serves the joint angles.
        acc_motion_gain: weight of the motion term of the gravity-direction noise (0 switches it off).
            The low-pass of ``R(q) a`` errs by about ``u / acc_lp_tau_s`` (divided by g), ``u`` being the
            horizontal velocity swing (a leaky integral, time constant ``acc_lp_tau_s``, of ``R(q) a``
            minus the low-pass). Its slow part, a low-pass of ``u`` with ``acc_motion_tau_s``, is
            correlated over about that time, so one update of length T gets the white-equivalent variance
            ``acc_motion_gain · 2 acc_motion_tau_s / T · |u_slow|² / (acc_lp_tau_s g)²`` (1 = that model
            as it stands). Slow translations then lean on the gyroscope, rotations on the accelerometer.
            1.5: with the lag state the filter also reads how the low-pass moves, which a slow translation
            moves too (BROAD slow/fast translation: 1.0 lets three of four trials fall behind VQF).
        acc_motion_tau_s: time constant of the slow part of the velocity swing, s.
        acc_motion_cap: the motion term is at most this many times ``acc_dir_std²`` (bounds the time the
            inclination follows the gyroscope alone); 12.5 · 0.04² = 0.02, the ceiling of 8 · 0.05² before
            the lag state.
        acc_dev_gain: while moving vigorously the gravity-direction noise grows by
            ``acc_dev_gain · (I − acc_dev_deadzone_m_s2) / g`` (added in quadrature), where the motion
            intensity ``I`` is a low-pass (time constant ``acc_dev_tau_s``) of ``|‖a‖ − g|``. Off (0) by
            default: the velocity-swing term covers vigorous motion, and on BROAD fast translation this
            term only cost accuracy.
        acc_dev_deadzone_m_s2: intensities up to this do not inflate the noise, m/s².
        acc_dev_tau_s: time constant of the motion intensity, s. It is slow on purpose: ordinary
            accelerations average out in the nav frame, and weights that follow each sample's deviation
            would bias that average (measured on BROAD: 0.9° → 13° RMSE on fast translation).
        acc_reject_m_s2: samples with ``|‖a‖ − g|`` above this do not enter the gravity average, m/s²
            (``inf`` by default for the same reason; saturated samples are rejected anyway).
        acc_gate_sigma: shock gate: a sample whose linear acceleration ``‖R(q) a − g e_z‖`` exceeds this many
            times its running RMS is kept out of the gravity measurement (0 switches the gate off); its
            gyroscope reading is used as usual. A tap or knock makes the accelerometer ring for a few
            samples at up to ~15 g; in the nav-frame average those samples are a velocity change that did
            not happen (BROAD tapping: up to 1° of tilt per hard tap). Human motion, including abrupt
            stops of a hand-held sensor (~3 g in one sample), stays below the threshold: on BROAD only the
            two tapping trials gate samples, and on the simulator's walking, home and calibration runs
            none. Gating only the first sample of such a real event costs more than gating nothing.
        acc_gate_tau_s: time constant of the running mean of the squared linear acceleration, s. It is
            winsorised: a gated sample enters at the threshold, so a burst does not widen the spread it is
            judged against, while the threshold still grows by a factor ``1 + dt/tau · (acc_gate_sigma² −
            1)`` per gated sample and so follows a genuinely new level of motion.
        acc_gate_floor_m_s2: added in quadrature to the running RMS, m/s²; with the default sigma a sensor at
            rest gates from 8·3 = 24 m/s² (2.4 g), one moving with a 3 m/s² RMS from 8·√(3² + 3²) ≈ 34 m/s².
        acc_gate_gyr_std_rad_s: one-sigma error of the gyroscope over a gated sample's interval, rad/s: a
            shock shakes the gyroscope as well (BROAD tapping: single-sample rate spikes of 1–2 rad/s), so
            each gated sample adds ``(acc_gate_gyr_std_rad_s · dt)²`` (dt its interval, at most ``max_dt_s``)
            to the attitude covariance and the gravity update pulls the tilt back sooner.
        rest_tau_s: time constant of the low-pass filters used by the rest detector, s.
        rest_gyr_dev_rad_s: rest needs ``‖ω − ω_lp‖`` below this, rad/s.
        rest_acc_dev_m_s2: rest needs ``‖a − a_lp‖`` below this, m/s².
        rest_gyr_max_rad_s: rest needs ``‖ω_lp‖`` below this (bounds the bias the detector may see), rad/s.
        rest_min_s: the conditions must hold this long before the sensor is declared at rest, s.
        rest_bias_std_rad_s: one-sigma noise of the bias measurement at rest, ``b = ω̄`` with ``ω̄`` the mean
            rate of one update period, rad/s; a period's mean enters once the rest has lasted ``rest_tau_s``
            beyond it (the detector's low-pass sees the slow onset of a turn about that late).
        init_att_std_rad: initial one-sigma inclination error after initialising from the
            accelerometer, rad.
        init_heading_std_rad: initial one-sigma heading error (gauge: heading starts at 0), rad.
        init_bias_std_rad_s: initial one-sigma gyroscope bias error, rad/s.
        max_dt_s: intervals longer than this are gaps: the gyroscope is not integrated across them
            and the attitude covariance is inflated, s.
        gap_rate_std_rad_s: assumed one-sigma rotation rate during a gap, rad/s.
        acc_saturation_m_s2: a sample with any accelerometer axis at or above this magnitude is
            saturated and rejected, m/s² (``inf`` disables the check).
        gyr_saturation_rad_s: the same for the gyroscope, rad/s.
    """

    gravity_m_s2: float = GRAVITY
    update_period_s: float = 0.02
    gyr_midpoint: bool = True
    gyr_noise_rad_s: float = 0.004
    gyr_scale_std: float = 0.005
    bias_walk_rad_s2: float = 1e-4
    acc_dir_std: float = 0.04
    acc_dir_std_rest: float = 0.02
    acc_lp_tau_s: float = 3.0
    acc_motion_gain: float = 1.5
    acc_motion_tau_s: float = 1.0
    acc_motion_cap: float = 12.5
    acc_dev_gain: float = 0.0
    acc_dev_deadzone_m_s2: float = 20.0
    acc_dev_tau_s: float = 2.0
    acc_reject_m_s2: float = math.inf
    acc_gate_sigma: float = 8.0
    acc_gate_tau_s: float = 1.0
    acc_gate_floor_m_s2: float = 3.0
    acc_gate_gyr_std_rad_s: float = 1.0
    rest_tau_s: float = 0.5
    rest_gyr_dev_rad_s: float = math.radians(2.0)
    rest_acc_dev_m_s2: float = 0.5
    rest_gyr_max_rad_s: float = math.radians(3.0)
    rest_min_s: float = 1.0
    rest_bias_std_rad_s: float = math.radians(0.2)
    init_att_std_rad: float = math.radians(2.0)
    init_heading_std_rad: float = math.radians(0.1)
    init_bias_std_rad_s: float = math.radians(1.0)
    max_dt_s: float = 0.1
    gap_rate_std_rad_s: float = 1.0
    acc_saturation_m_s2: float = 16.0 * 9.80665
    gyr_saturation_rad_s: float = math.radians(2000.0)
