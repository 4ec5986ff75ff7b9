"""Keyframes and IMU preintegration (model.md §1.2).

All seven IMUs are first resampled onto one common time grid (the pelvis clock, see
:func:`kinestream.estimator.solve.common_grid`). A keyframe is placed every ``samples_per_keyframe``
samples: keyframe ``k`` sits at sample ``k·N`` and its angular-velocity variable is tied to that very
sample (bioslam used the sample before, one sample off the keyframe time). The IMU factor between
keyframes ``k`` and ``k+1`` preintegrates the intervals from sample ``k·N`` to ``(k+1)·N``, each with
its own time step and the midpoint values of :func:`interval_samples`.
"""

from __future__ import annotations

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation


def keyframe_indices(n_samples: int, samples_per_keyframe: int) -> np.ndarray:
    """Sample index of every keyframe: 0, N, 2N, … ≤ n_samples − 1."""
    if samples_per_keyframe < 1:
        raise ValueError("samples_per_keyframe must be >= 1")
    return np.arange(0, n_samples, samples_per_keyframe)


def preintegrate(params: gtsam.PreintegrationParams, t_s: np.ndarray, acc_m_s2: np.ndarray,
                 gyr_rad_s: np.ndarray, i0: int, i1: int, bias: gtsam.imuBias.ConstantBias
                 ) -> gtsam.PreintegratedImuMeasurements:
    """Preintegrate from sample i0 to sample i1 (sensor frame specific force, m/s², and rate, rad/s),
    one :func:`interval_samples` value per sampling interval; ``bias`` is the linearisation point of
    the bias."""
    pim = gtsam.PreintegratedImuMeasurements(params, bias)
    for a, w, dt in zip(*interval_samples(t_s[i0:i1 + 1], acc_m_s2[i0:i1 + 1], gyr_rad_s[i0:i1 + 1]),
                        strict=True):
        pim.integrateMeasurement(a, w, float(dt))
    return pim


def interval_samples(t_s: np.ndarray, acc_m_s2: np.ndarray, gyr_rad_s: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (specific force, rate, dt) held over each sampling interval [t_i, t_{i+1}]: (N−1, 3),
    (N−1, 3), (N−1,) from N samples (sensor frame, m/s², rad/s, s).

    A sample is the instantaneous value at its own time. GTSAM's integrateMeasurement holds the
    value it is given over the interval and rotates the specific force with the orientation at the
    interval's start. Handing it sample i itself integrates the signal half a sample late (2.5 ms at
    200 Hz: the keyframe-to-keyframe rotations then lag the gyro-integrated orientations by about
    dt/2 · Δω, several times the preintegration's own rotation sigma in gait). So the rate is the
    mean of the interval's two end samples, and the specific force is their mean carried back from
    the interval's midpoint to its start by half the interval's rotation (midpoint rule for both;
    the fusion filter's default, ``FusionParams.gyr_midpoint``, treats the gyroscope the same way).
    """
    acc = np.asarray(acc_m_s2, dtype=float)
    gyr = np.asarray(gyr_rad_s, dtype=float)
    dt = np.diff(np.asarray(t_s, dtype=float))
    w = 0.5 * (gyr[:-1] + gyr[1:])
    a = Rotation.from_rotvec(w * (0.5 * dt)[:, None]).apply(0.5 * (acc[:-1] + acc[1:]))
    return a, w, dt
