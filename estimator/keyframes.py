"""Keyframes and IMU preintegration (model.md §1.2).

All seven IMUs are first resampled onto one common time grid (the pelvis clock, see
:func:`kinestream.estimator.solve.common_grid`). A keyframe is placed every ``samples_per_keyframe``
samples: keyframe ``k`` sits at sample ``k·N`` and its angular-velocity variable is tied to that very
sample (bioslam used the sample before, one sample off the keyframe time). The IMU factor between
keyframes ``k`` and ``k+1`` preintegrates samples ``k·N … (k+1)·N − 1`` with their own time steps.
"""

from __future__ import annotations

import gtsam
import numpy as np


def keyframe_indices(n_samples: int, samples_per_keyframe: int) -> np.ndarray:
    """Sample index of every keyframe: 0, N, 2N, … ≤ n_samples − 1."""
    if samples_per_keyframe < 1:
        raise ValueError("samples_per_keyframe must be >= 1")
    return np.arange(0, n_samples, samples_per_keyframe)


def preintegrate(params: gtsam.PreintegrationParams, t_s: np.ndarray, acc_m_s2: np.ndarray,
                 gyr_rad_s: np.ndarray, i0: int, i1: int, bias: gtsam.imuBias.ConstantBias
                 ) -> gtsam.PreintegratedImuMeasurements:
    """Preintegrate samples i0 … i1−1 (sensor frame specific force, m/s², and rate, rad/s).

    Sample i is held over [t_i, t_{i+1}]; ``bias`` is the linearisation point of the bias.
    """
    pim = gtsam.PreintegratedImuMeasurements(params, bias)
    dts = np.diff(t_s[i0:i1 + 1])
    for i, dt in zip(range(i0, i1), dts, strict=True):
        pim.integrateMeasurement(acc_m_s2[i], gyr_rad_s[i], float(dt))
    return pim


def integrate_rotation(R0: np.ndarray, gyr_rad_s: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """Orientations (N, 3, 3) from R0 by integrating body rates (sample i held over [t_i, t_{i+1}])."""
    from scipy.spatial.transform import Rotation

    n = len(t_s)
    dts = np.diff(t_s)
    steps = Rotation.from_rotvec(gyr_rad_s[:-1] * dts[:, None]).as_matrix()
    out = np.empty((n, 3, 3))
    out[0] = R0
    for i in range(1, n):
        out[i] = out[i - 1] @ steps[i - 1]
    return out
