"""The static variables of the body model, as solved: what a calibration file holds."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinestream.estimator import frames


@dataclass
class Statics:
    """Static model variables (IMU frames): vectors (m), unit axes, pelvis up, gyro/accel biases."""

    vectors: dict[str, np.ndarray]
    axes: dict[str, np.ndarray]
    pelvis_up: np.ndarray
    gyr_bias: dict[str, np.ndarray] = field(default_factory=dict)
    acc_bias: dict[str, np.ndarray] = field(default_factory=dict)
    #: right direction of the pelvis in its IMU frame when the hip centres were not observable (the
    #: hips moved ~1-DOF): the shared pelvis hip axis (without a hip hinge, the knee axes' mean);
    #: None = use the hip-centre line (Eq. 2).
    pelvis_right: np.ndarray | None = None

    def frames(self) -> dict[str, np.ndarray]:
        """Anatomical M of pelvis, thighs and shanks (see :func:`frames.static_frames`)."""
        return frames.static_frames(self.vectors, self.axes, self.pelvis_up, self.pelvis_right)
