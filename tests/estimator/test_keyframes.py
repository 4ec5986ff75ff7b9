"""IMU preintegration between keyframes: each sampling interval takes the mean of its end samples,
so a rate or specific force that varies linearly over the interval is integrated without the
half-sample lag of holding each sample over the following interval."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from kinestream.estimator.keyframes import interval_samples, keyframe_indices, preintegrate
from kinestream.estimator.noise import NoiseParams, preintegration_params


def test_interval_samples_are_the_midpoint_values():
    t = np.array([0.0, 0.01, 0.03])
    gyr = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 3.0], [0.0, 0.0, 5.0]])
    acc = np.array([[1.0, 0.0, 0.0], [3.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    a, w, dt = interval_samples(t, acc, gyr)
    np.testing.assert_allclose(dt, [0.01, 0.02])
    np.testing.assert_allclose(w, [[0, 0, 2.0], [0, 0, 4.0]])
    # the mean specific force turned back by half the interval's rotation (about z)
    half = 0.5 * w[:, 2] * dt
    np.testing.assert_allclose(a, np.column_stack([[2.0, 4.0] * np.cos(half), [2.0, 4.0] * np.sin(half),
                                                   [0.0, 0.0]]), atol=1e-15)


def test_keyframe_indices():
    np.testing.assert_array_equal(keyframe_indices(11, 5), [0, 5, 10])
    with pytest.raises(ValueError):
        keyframe_indices(10, 0)


def test_preintegration_of_linearly_varying_rate_and_acceleration_is_exact():
    rate_hz, T = 200.0, 0.2
    t = np.arange(0.0, T + 0.5 / rate_hz, 1.0 / rate_hz)
    alpha = 20.0  # rad/s², about a fixed axis (a swinging shank's order of magnitude)
    axis = np.array([0.6, 0.0, 0.8])
    gyr = np.outer(alpha * t, axis)
    # specific force along the rotation axis (so it does not turn with the body), growing linearly
    jerk = 5.0
    acc = np.outer(jerk * t, axis)
    params = preintegration_params(NoiseParams(), 9.81)
    pim = preintegrate(params, t, acc, gyr, 0, len(t) - 1, gtsam.imuBias.ConstantBias())
    angle = np.linalg.norm(gtsam.Rot3.Logmap(pim.deltaRij()))
    assert angle == pytest.approx(alpha * T ** 2 / 2, rel=1e-9)
    # (holding each sample over the next interval would be short by alpha·T·dt/2 = 0.01 rad)
    np.testing.assert_allclose(pim.deltaVij(), axis * jerk * T ** 2 / 2, rtol=1e-9, atol=1e-12)
    assert pim.deltaTij() == pytest.approx(T)


def test_specific_force_fixed_in_nav_while_the_body_turns():
    """Standing still in nav while the sensor spins at 5 rad/s (a swinging shank's rate): the
    preintegrated velocity change is the nav specific force times T, seen from the start frame."""
    rate_hz, T, w = 200.0, 0.2, 5.0
    t = np.arange(0.0, T + 0.5 / rate_hz, 1.0 / rate_hz)
    axis = np.array([1.0, 0.0, 0.0])
    gyr = np.tile(w * axis, (len(t), 1))
    f_nav = np.array([0.0, 0.0, 9.81])
    R = [gtsam.Rot3.Expmap(axis * w * ti).matrix() for ti in t]
    acc = np.array([Ri.T @ f_nav for Ri in R])
    pim = preintegrate(preintegration_params(NoiseParams(), 9.81), t, acc, gyr, 0, len(t) - 1,
                       gtsam.imuBias.ConstantBias())
    np.testing.assert_allclose(pim.deltaVij(), f_nav * T, atol=2e-4)  # R_0 = I
    # (the mean of the two end samples not turned back to the interval start: off by
    # w·dt/2·|f|·T = 0.025 m/s)
