"""Angular-velocity factor: ties the per-keyframe angular-velocity variable to one gyro sample.

Residual (IMU frame, rad/s), keys (w_k: Vector3, b: imuBias.ConstantBias)::

    e = w_k + b_g - w_meas

``w_k`` is the bias-free angular velocity of the IMU in its own frame; ``b_g`` the gyro part of the
bias (GTSAM's bias tangent is [accel(3), gyro(3)]). The residual is linear, so the Jacobians are
constant: de/dw = I, de/db = [0 | I].
"""

from __future__ import annotations

import gtsam
import numpy as np

_J_W = np.eye(3)
_J_B = np.hstack([np.zeros((3, 3)), np.eye(3)])


def angvel_error(w: np.ndarray, b_gyr: np.ndarray, w_meas: np.ndarray) -> np.ndarray:
    """Residual w + b_g - w_meas (3,), rad/s."""
    return w + b_gyr - w_meas


def angvel_factor(w_key: int, bias_key: int, w_meas: np.ndarray, noise: gtsam.noiseModel.Base
                  ) -> gtsam.CustomFactor:
    """Build the factor for one IMU and keyframe; ``w_meas`` is the raw gyro sample (rad/s)."""
    w_meas = np.asarray(w_meas, dtype=float).copy()

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        w = values.atVector(this.keys()[0])
        b = values.atConstantBias(this.keys()[1]).gyroscope()
        if jacobians is not None:
            jacobians[0] = _J_W
            jacobians[1] = _J_B
        return angvel_error(w, b, w_meas)

    return gtsam.CustomFactor(noise, [w_key, bias_key], error)
