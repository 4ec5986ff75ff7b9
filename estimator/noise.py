"""Every noise value of the body model, named once, with its unit and the reason for its size.

GTSAM minimises 0.5·Σ‖e‖²_Σ with diagonal Gaussians; the values below are one-sigma. They are chosen
from the physics of the problem (sensor grade, soft-tissue motion of skin-mounted IMUs, anatomy), not
fitted to a particular recording.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np


@dataclass(frozen=True)
class NoiseParams:
    """One-sigma values of all factors.

    Attributes:
        acc_noise_density: accelerometer white noise in preintegration, m/s²/√Hz. Looser than a MEMS
            data sheet (~1e-3) because skin-mounted sensors wobble (soft tissue, heel-strike ringing).
        gyr_noise_density: gyroscope white noise in preintegration, rad/s/√Hz (same reasoning).
        integration_sigma: GTSAM integration-error density (position from velocity), m/s/√Hz.
        angvel_sigma: angular-velocity factor, rad/s: the keyframe rate variable follows the gyro.
        joint_centre_sigma: joint-centre coincidence, m, isotropic (the nav heading is arbitrary, so
            nav-axis anisotropy is meaningless); covers soft-tissue motion of the sensor (~1–2 cm).
        hinge_sigma_knee: knee hinge residual, rad/s (the knee rotates a few degrees about its other
            axes during gait, at rates of a few tenths of rad/s).
        hinge_sigma_hip: loose hip hinge, rad/s (the hip is a ball joint: only a weak heading cue).
        hinge_sigma_ankle: loose ankle hinge, rad/s.
        axis_prior_sigma: prior on hinge axes identified from the data, rad (tangent space).
        axis_prior_sigma_calibrated: prior on axes taken from a calibration file, rad (the hip axes
            a window carries over to the next, and the streaming estimator's calibrated hip and
            knee axes).
        axis_prior_sigma_hinge_calibrated: prior on the calibration file's knee and ankle axes in an
            offline solve, and on the ankle axes in the streaming estimator, rad: the calibration task
            swings those hinges through large ranges and finds the anatomical axes within ~1–2°,
            while a gait window on its own turns them 2–13° toward a functional axis that takes up
            soft-tissue motion.
        vector_prior_sigma: prior on IMU→joint vectors from the data-driven initialisation, m.
        vector_prior_sigma_calibrated: prior on vectors from a calibration file, m (the paper's
            augmentation 1, there for the four hip-connected vectors; here for every vector the
            calibration located).
        femur_length / femur_length_sigma / femur_min / femur_max: femur segment, m (ANSUR II pooled,
            sigma widened to cover tall and short subjects).
        tibia_length / tibia_length_sigma / tibia_min / tibia_max: tibia, m.
        hip_width / hip_width_sigma / hip_width_min / hip_width_max: hip-centre separation, m.
        limit_sigma: one-sided segment length limit penalty, m.
        equality_sigma: left/right segment length equality, m.
        axis_angle_sigma: knee axis to femur/tibia angle, rad (around 90°, anatomical spread).
        bias_acc_sigma / bias_gyr_sigma: prior on the static per-window IMU bias, m/s² and rad/s.
        bias_acc_sigma_calibrated: accelerometer bias prior of a solve that starts from a calibration
            file, m/s²: a few mg, the residual bias of a factory-calibrated MEMS accelerometer. With
            ``bias_acc_sigma`` instead, the static bias absorbs a constant tilt of the IMU (1° of tilt
            is 0.17 m/s² of gravity) and the joint constraints pull the thigh and shank IMUs 4–8° out
            of their gravity-consistent tilt in the sagittal plane (measured against the simulator's
            true IMU orientations; the fused orientations are within 0.1° in the mean): the knee
            flexion offset then sits in the orientations, and only vectors free to move far from the
            calibrated ones (several cm) hide it.
        gauge_position_sigma: pelvis IMU position at the first keyframe, m (gauge).
        gauge_yaw_sigma: pelvis IMU heading at the first keyframe, rad (gauge).
        gauge_tilt_sigma: pelvis IMU roll/pitch prior at the first keyframe, rad (weak; gravity in the
            IMU factors observes the tilt).
        gauge_velocity_sigma: pelvis velocity at the first keyframe, m/s (weak: only removes the
            common-velocity gauge of all IMUs, which no angle depends on).
    """

    acc_noise_density: float = 0.05
    gyr_noise_density: float = 2e-3
    integration_sigma: float = 1e-4
    angvel_sigma: float = 2e-3
    joint_centre_sigma: float = 0.02
    hinge_sigma_knee: float = 0.3
    hinge_sigma_hip: float = 0.6
    hinge_sigma_ankle: float = 0.6
    axis_prior_sigma: float = 0.3
    axis_prior_sigma_calibrated: float = 0.05
    axis_prior_sigma_hinge_calibrated: float = np.radians(1.0)
    vector_prior_sigma: float = 0.1
    vector_prior_sigma_calibrated: float = 0.01
    femur_length: float = 0.42
    femur_length_sigma: float = 0.06
    femur_min: float = 0.30
    femur_max: float = 0.56
    tibia_length: float = 0.42
    tibia_length_sigma: float = 0.06
    tibia_min: float = 0.30
    tibia_max: float = 0.56
    hip_width: float = 0.18
    hip_width_sigma: float = 0.04
    hip_width_min: float = 0.10
    hip_width_max: float = 0.30
    limit_sigma: float = 1e-3
    equality_sigma: float = 0.005
    axis_angle_sigma: float = np.radians(8.0)
    bias_acc_sigma: float = 0.3
    bias_acc_sigma_calibrated: float = 0.05
    bias_gyr_sigma: float = 0.05
    gauge_position_sigma: float = 1e-3
    gauge_yaw_sigma: float = 1e-3
    gauge_tilt_sigma: float = 0.2
    gauge_velocity_sigma: float = 1.0


def iso(dim: int, sigma: float) -> gtsam.noiseModel.Base:
    """Isotropic Gaussian of dimension ``dim`` and one-sigma ``sigma``."""
    return gtsam.noiseModel.Isotropic.Sigma(dim, float(sigma))


def diag(sigmas) -> gtsam.noiseModel.Base:
    """Diagonal Gaussian with the given one-sigma values."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=float))


def preintegration_params(p: NoiseParams, gravity_m_s2: float) -> gtsam.PreintegrationParams:
    """GTSAM preintegration parameters for a z-up nav frame with gravity −g ẑ."""
    params = gtsam.PreintegrationParams.MakeSharedU(gravity_m_s2)
    params.setAccelerometerCovariance(np.eye(3) * p.acc_noise_density ** 2)
    params.setGyroscopeCovariance(np.eye(3) * p.gyr_noise_density ** 2)
    params.setIntegrationCovariance(np.eye(3) * p.integration_sigma ** 2)
    return params


def pelvis_gauge_noise(p: NoiseParams, R_imu_to_nav: np.ndarray) -> gtsam.noiseModel.Base:
    """Pose3 prior noise on the first pelvis pose: tight on position and nav heading, weak on tilt.

    The Pose3 rotation tangent is in the IMU frame; the nav up axis seen from the IMU is R^T ẑ, so the
    rotational covariance is built in nav axes (tilt, tilt, yaw) and rotated into the IMU frame.
    """
    R = np.asarray(R_imu_to_nav)
    cov_nav = np.diag([p.gauge_tilt_sigma ** 2, p.gauge_tilt_sigma ** 2, p.gauge_yaw_sigma ** 2])
    cov = np.zeros((6, 6))
    cov[:3, :3] = R.T @ cov_nav @ R
    cov[3:, 3:] = R.T @ (np.eye(3) * p.gauge_position_sigma ** 2) @ R
    return gtsam.noiseModel.Gaussian.Covariance(cov)
