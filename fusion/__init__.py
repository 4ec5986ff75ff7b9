"""Per-IMU orientation front end: a filterpy error-state EKF (attitude + gyro bias), no magnetometer.

Public API: :class:`OrientationFilter` (streaming, one sample at a time), :func:`run_batch` (arrays,
optionally forward–backward smoothed), :class:`FusionParams`, :class:`FusionResult`.
"""

from kinestream.fusion.batch import FusionResult, run_batch
from kinestream.fusion.ekf import OrientationFilter
from kinestream.fusion.params import FusionParams

__all__ = ["FusionParams", "FusionResult", "OrientationFilter", "run_batch"]
