"""The statics most windows of a self-calibrated recording agree on.

Self-calibrated, every window of the offline solve re-estimates the IMU→joint vectors and the knee
and ankle axes under loose priors (the recording is all the calibration there is), and some windows'
data pull them to a different solution. Measured on a simulated 10-minute home walk (seed 11): in 5
of 20 windows, the first included, the right knee centre slid 3.6 cm along the knee axis in both
the thigh and the shank IMU frames and the knee axis turned 5°; the thigh long axis then tilted by
4-7° and those windows' hip flexion offset by 4°, hip adduction by 3° and knee flexion by 2°
against the other 15 (whose vectors agree within 5 mm, and with the simulator's to 1 cm). Relative
RMSE, which spans the recording, counts those jumps as error.

:func:`consensus_statics` takes the component-wise median of the windows' statics (robust while
fewer than half the windows depart), and :func:`kinestream.estimator.solve.solve_arrays` then
solves every window on it as on a calibration. Hip axes are included only as the median's
starting point: each window identifies its own gait hip axis by design (see
:func:`~kinestream.estimator.solve.solve_window`).
"""

from __future__ import annotations

import numpy as np

from kinestream.estimator.statics import Statics


def _median_direction(vs: list[np.ndarray]) -> np.ndarray:
    """Unit component-wise median of unit vectors (signs aligned with the first)."""
    ref = np.asarray(vs[0], float)
    m = np.median([np.asarray(v, float) * (1.0 if np.dot(v, ref) >= 0 else -1.0) for v in vs], axis=0)
    return m / np.linalg.norm(m)


def consensus_statics(statics: list[Statics]) -> Statics:
    """Component-wise median of the windows' vectors (m) and biases; unit median of their axes.

    Pelvis up comes from the first window (a self-calibration holds it for all of them); the pelvis
    right axis, when the windows have one, is the median direction of theirs.
    """
    first = statics[0]

    def median(get, names):
        return {n: np.median([np.asarray(get(s)[n], float) for s in statics], axis=0) for n in names}

    axes = {n: _median_direction([s.axes[n] for s in statics]) for n in first.axes}
    right = (None if first.pelvis_right is None
             else _median_direction([s.pelvis_right for s in statics if s.pelvis_right is not None]))
    return Statics(median(lambda s: s.vectors, first.vectors), axes, np.asarray(first.pelvis_up, float),
                   median(lambda s: s.gyr_bias, first.gyr_bias), median(lambda s: s.acc_bias, first.acc_bias),
                   right)
