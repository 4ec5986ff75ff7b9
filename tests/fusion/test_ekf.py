"""Orientation filter: convergence, bias, known rotations, rejection of bad samples, time steps and gaps."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from fusion_synth import G, heading_deg, inclination_deg, synth, to_rotation
from scipy.spatial.transform import Rotation

from kinestream.fusion import FusionParams, OrientationFilter, run_batch
from kinestream.records import OrientationEstimate, SampleFlag

FS = 200.0


def _static(duration_s: float, R0: Rotation, bias_deg_s=(0.0, 0.0, 0.0), seed: int = 0):
    t = np.arange(int(duration_s * FS)) / FS
    acc, gyr, q = synth(t, lambda _t: np.zeros(3), R0, bias=np.radians(bias_deg_s), gyr_noise=0.002,
                        acc_noise=0.02, seed=seed, substeps=1)
    return t, acc, gyr, q


def test_static_converges_to_gravity_within_2s_from_a_wrong_start():
    R0 = Rotation.from_euler("xyz", [25.0, -40.0, 70.0], degrees=True)
    t, acc, gyr, q_true = _static(4.0, R0)
    flt = OrientationFilter()
    # start 30° off in inclination, saying so in the covariance
    wrong = Rotation.from_rotvec(np.radians([30.0, 0.0, 0.0])) * R0
    flt.set_state(-1.0 / FS, wrong.as_quat(scalar_first=True), np.zeros(3),
                  np.diag([math.radians(30.0) ** 2] * 3 + [math.radians(1.0) ** 2] * 3))
    q = np.array([flt.update(t[i], acc[i], gyr[i]).q_wxyz for i in range(len(t))])
    err = inclination_deg(q, q_true)
    assert err[0] > 25.0
    assert np.all(err[t >= 2.0] < 0.5), err[t >= 2.0].max()


def test_static_start_from_accelerometer_is_level_at_once():
    R0 = Rotation.from_euler("xyz", [-60.0, 10.0, 0.0], degrees=True)
    t, acc, gyr, q_true = _static(2.0, R0)
    r = run_batch(t, acc, gyr)
    assert inclination_deg(r.q_wxyz, q_true).max() < 0.5


def test_gyro_bias_of_1_deg_s_estimated_within_0_05_deg_s():
    bias = (1.0, -0.6, 0.8)  # °/s, |b| > 1°/s
    t, acc, gyr, q_true = _static(6.0, Rotation.from_euler("xyz", [10.0, 20.0, 30.0], degrees=True), bias)
    r = run_batch(t, acc, gyr)
    est = np.degrees(r.gyr_bias_rad_s)
    late = t >= 3.0
    assert np.all(np.abs(est[late] - np.array(bias)) < 0.05), np.abs(est[late] - bias).max(axis=0)
    assert r.at_rest[late].all() and not r.at_rest[t < 0.5].any()
    # with the bias locked the heading stops drifting: < 0.05° over the last 3 s
    h = heading_deg(r.q_wxyz[late], q_true[late])
    assert np.ptp(h) < 0.05
    # and the reported bias uncertainty has shrunk to well below the error bound
    assert np.sqrt(np.diag(r.cov[-1])[3:]).max() < math.radians(0.05)


@pytest.mark.parametrize("axis", [(1.0, 2.0, 3.0), (0.0, 0.0, 1.0), (1.0, -1.0, 0.0)])
def test_rotation_about_known_axis_reproduces_angle(axis):
    axis = np.asarray(axis) / np.linalg.norm(axis)
    rate = math.radians(90.0)
    t = np.arange(int(3.0 * FS)) / FS
    on = (t > 0.5) & (t <= 2.5)  # 2 s at 90°/s = 180°

    def w(tt):
        return axis * rate if 0.5 < tt <= 2.5 else np.zeros(3)

    R0 = Rotation.from_euler("xyz", [5.0, -15.0, 0.0], degrees=True)
    acc, gyr, q_true = synth(t, w, R0, substeps=10)
    assert on.sum() == 400
    r = run_batch(t, acc, gyr)
    rel = (to_rotation(r.q_wxyz[0]).inv() * to_rotation(r.q_wxyz[-1])).as_rotvec()
    assert abs(math.degrees(np.linalg.norm(rel)) - 180.0) < 0.5
    assert abs(abs(float(rel @ axis)) / np.linalg.norm(rel) - 1.0) < 1e-4
    assert inclination_deg(r.q_wxyz, q_true).max() < 0.5


def test_nan_inf_and_saturated_samples_are_rejected_and_leave_state_untouched():
    t = np.arange(int(4.0 * FS)) / FS
    acc, gyr, _ = synth(t, lambda tt: np.array([0.5 * math.sin(3 * tt), 0.3, -0.2]),
                        Rotation.identity(), gyr_noise=0.002, acc_noise=0.02, substeps=4)
    clean = run_batch(t, acc, gyr)
    # after some good samples, add a bad one (time between this sample and the next, or repeated)
    bad = {
        100: (np.array([np.nan, 0.0, 9.8]), np.zeros(3), 0, 0.4),
        101: (np.zeros(3) + 1.0, np.array([0.0, np.inf, 0.0]), 0, 0.4),
        200: (acc[200], gyr[200] + 5.0, 0, 0.0),  # repeated time stamp
        300: (acc[300], gyr[300] + 3.0, int(SampleFlag.INVALID), 0.5),  # flagged, plausible numbers
        350: (np.array([0.0, 0.0, 9.8]), np.array([0.0, 0.0, 40.0]), 0, 0.5),  # beyond 2000°/s
        600: (np.array([0.0, 0.0, 9.8]), np.array([0.0, 0.0, 1.0]), int(SampleFlag.SATURATED), 0.5),
        601: (np.array([0.0, 0.0, 200.0]), np.zeros(3), 0, 0.5),  # beyond 16 g
    }
    t_b, acc_b, gyr_b, fl_b, good = [], [], [], [], []
    for k in range(len(t)):
        t_b.append(t[k]), acc_b.append(acc[k]), gyr_b.append(gyr[k]), fl_b.append(0), good.append(True)
        if k in bad:
            a, g, f, frac = bad[k]
            t_b.append(t[k] + frac / FS), acc_b.append(a), gyr_b.append(g), fl_b.append(f)
            good.append(False)
    dirty = run_batch(np.array(t_b), np.array(acc_b), np.array(gyr_b), flags=np.array(fl_b))
    assert dirty.rejected == len(bad) and clean.rejected == 0
    good = np.array(good)
    np.testing.assert_array_equal(dirty.q_wxyz[good], clean.q_wxyz)
    np.testing.assert_array_equal(dirty.gyr_bias_rad_s[good], clean.gyr_bias_rad_s)
    np.testing.assert_array_equal(dirty.cov[good], clean.cov)
    # a rejected sample reports the state of the sample before it
    np.testing.assert_array_equal(dirty.q_wxyz[~good], clean.q_wxyz[sorted(bad)])
    assert np.all(np.isfinite(dirty.q_wxyz)) and np.all(np.isfinite(dirty.cov))


def test_streaming_rejects_malformed_input_without_raising():
    flt = OrientationFilter(segment="shank_r")
    est = flt.update(0.0, [1.0, 2.0], [0.0, 0.0, 0.0])  # wrong length
    assert isinstance(est, OrientationEstimate) and est.segment == "shank_r"
    assert np.all(np.isnan(est.q_wxyz)) and not flt.initialized
    flt.update("abc", [0.0, 0.0, G], [0.0, 0.0, 0.0])
    assert flt.rejected == 2
    est = flt.update(0.01, [0.0, 0.0, G], [0.0, 0.0, 0.0])
    assert flt.initialized and np.allclose(est.q_wxyz, [1.0, 0.0, 0.0, 0.0])


def test_irregular_time_steps_integrate_correctly():
    rng = np.random.default_rng(3)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.002, 0.009, 599))])
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])

    def w(tt):
        return axis * math.radians(120.0) * (1.0 + 0.5 * math.sin(2 * tt))

    acc, gyr, q_true = synth(t, w, Rotation.from_euler("xy", [30.0, 10.0], degrees=True), substeps=10)
    r = run_batch(t, acc, gyr)
    assert r.gaps == 0 and r.rejected == 0
    h = heading_deg(r.q_wxyz, q_true)
    assert inclination_deg(r.q_wxyz, q_true).max() < 0.5
    assert np.abs(h - h[0]).max() < 0.5


def test_gap_is_counted_not_integrated_and_inclination_recovers():
    # static, then a 0.6 s gap during which the sensor turned 60° about x, then static again
    R0 = Rotation.from_euler("xyz", [5.0, 5.0, 0.0], degrees=True)
    t1 = np.arange(int(2.0 * FS)) / FS
    acc1, gyr1, q1 = synth(t1, lambda _t: np.zeros(3), R0, gyr_noise=0.002, acc_noise=0.02, substeps=1)
    R1 = R0 * Rotation.from_euler("x", 60.0, degrees=True)
    t2 = t1[-1] + 0.6 + np.arange(int(3.0 * FS)) / FS
    acc2, gyr2, q2 = synth(t2, lambda _t: np.zeros(3), R1, gyr_noise=0.002, acc_noise=0.02, seed=1,
                           substeps=1)
    t = np.concatenate([t1, t2])
    acc, gyr, q_true = (np.concatenate(p) for p in ((acc1, acc2), (gyr1, gyr2), (q1, q2)))
    flt = OrientationFilter()
    est = [flt.update(t[i], acc[i], gyr[i]) for i in range(len(t))]
    assert flt.gaps == 1 and flt.rejected == 0
    q = np.array([e.q_wxyz for e in est])
    err = inclination_deg(q, q_true)
    assert np.all(err[t > t2[0] + 1.0] < 1.0)
    # the heading became uncertain: its variance grew by the gap
    i = len(t1)
    assert est[i].cov[2, 2] > est[i - 1].cov[2, 2] + (0.5 * 0.6) ** 2
    # the smoother runs across the gap too, also when the gap follows the very first sample (where the
    # lag of the just-started gravity low-pass is known exactly, so its prior covariance is singular)
    for start in (0, len(t1) - 1):
        sm = run_batch(t[start:], acc[start:], gyr[start:], smooth=True)
        assert sm.gaps == 1 and np.all(np.isfinite(sm.q_wxyz))
        assert np.all(inclination_deg(sm.q_wxyz, q_true[start:])[t[start:] > t2[0] + 1.0] < 1.0)


def test_batch_equals_streaming_exactly():
    rng = np.random.default_rng(5)
    t = np.arange(int(5.0 * FS)) / FS + 100.0
    t[400:] += 0.3  # a gap
    acc, gyr, _ = synth(t, lambda tt: np.array([math.sin(tt), 0.5 * math.cos(3 * tt), 0.2]),
                        Rotation.from_euler("z", 40.0, degrees=True), bias=np.radians([0.5, 0.2, -0.3]),
                        gyr_noise=0.003, acc_noise=0.05, substeps=2,
                        acc_nav=lambda tt: np.array([2.0 * math.sin(5 * tt), 0.0, 1.0 * math.cos(4 * tt)]))
    acc[rng.integers(0, len(t), 10)] = np.nan
    flags = np.zeros(len(t), dtype=int)
    flags[rng.integers(0, len(t), 10)] = int(SampleFlag.SATURATED)
    params = FusionParams(update_period_s=0.03)
    r = run_batch(t, acc, gyr, params=params, flags=flags)
    flt = OrientationFilter(params)
    est = [flt.update(t[i], acc[i], gyr[i], flags[i]) for i in range(len(t))]
    np.testing.assert_array_equal(r.q_wxyz, np.array([e.q_wxyz for e in est]))
    np.testing.assert_array_equal(r.gyr_bias_rad_s, np.array([e.gyr_bias_rad_s for e in est]))
    np.testing.assert_array_equal(r.cov, np.array([e.cov for e in est]))
    np.testing.assert_array_equal(r.at_rest, np.array([e.at_rest for e in est]))
    assert (r.rejected, r.gaps) == (flt.rejected, flt.gaps) and r.gaps == 1 and r.rejected >= 10


def _moving_case(seed: int = 2):
    t = np.arange(int(40.0 * FS)) / FS

    def envelope(tt):  # 7 s moving, 3 s still, with smooth 0.5 s ramps (no rate steps)
        u = tt % 10.0
        ramp = min(u / 0.5, 1.0, max((7.0 - u) / 0.5, 0.0))
        return 0.5 - 0.5 * math.cos(math.pi * ramp)

    def w(tt):
        s = envelope(tt)
        return s * np.array([1.5 * math.sin(1.3 * tt), 1.0 * math.sin(0.7 * tt + 1.0),
                             0.8 * math.cos(0.9 * tt)])

    def a(tt):
        s = envelope(tt)
        return s * np.array([3.0 * math.sin(6.0 * tt), 2.0 * math.cos(5.0 * tt), 2.0 * math.sin(7.0 * tt)])

    return t, *synth(t, w, Rotation.identity(), bias=np.radians([0.8, -0.5, 0.6]), acc_nav=a,
                     gyr_noise=0.004, acc_noise=0.05, seed=seed, substeps=2)


def rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2)))


def _forward_and_smoothed(t, acc, gyr, q_true):
    """Forward and smoothed batch results and their inclination errors (deg) against the truth."""
    fwd = run_batch(t, acc, gyr)
    sm = run_batch(t, acc, gyr, smooth=True)
    return fwd, sm, inclination_deg(fwd.q_wxyz, q_true), inclination_deg(sm.q_wxyz, q_true)


def test_smoothing_improves_inclination_and_keeps_heading_continuous():
    t, acc, gyr, q_true = _moving_case()
    fwd, sm, e_f, e_s = _forward_and_smoothed(t, acc, gyr, q_true)
    assert rms(e_s) < 0.9 * rms(e_f), (rms(e_s), rms(e_f))
    assert rms(e_s) < 1.0
    # heading gauge: no jumps beyond what the motion itself does between samples
    h = heading_deg(sm.q_wxyz, q_true)
    assert np.abs(np.diff(h)).max() < 0.05
    assert abs(h[0]) < 0.1  # starts in the forward pass's gauge
    # the smoothed bias knows the bias from the start (the forward pass learns it at the first rest)
    assert np.abs(np.degrees(sm.gyr_bias_rad_s[10]) - [0.8, -0.5, 0.6]).max() < 0.15
    assert np.abs(np.degrees(fwd.gyr_bias_rad_s[10]) - [0.8, -0.5, 0.6]).max() > 0.3
    # covariances stay symmetric positive definite
    assert np.all(np.linalg.eigvalsh(sm.cov[::50]) > 0)


def test_forward_heading_does_not_jump_when_rest_reveals_the_bias():
    """The bias learnt at the onset of rest corrects the bias, not the heading already integrated:
    the forward output turns only with the gyroscope (heading error changes < 0.05° per sample)."""
    t, acc, gyr, q_true = _moving_case()
    fwd = run_batch(t, acc, gyr)
    h = heading_deg(fwd.q_wxyz, q_true)
    assert np.abs(np.diff(h)).max() < 0.05
    # the bias is still learnt at rest (heading drift stops)
    assert np.abs(np.degrees(fwd.gyr_bias_rad_s[-1]) - [0.8, -0.5, 0.6]).max() < 0.1
    assert np.all(np.linalg.eigvalsh(fwd.cov[::50]) > 0)


def test_oscillating_linear_acceleration_does_not_bias_inclination():
    # fixed orientation, 10 m/s² oscillation along a tilted line: horizontal and vertical parts are
    # correlated, which biases a gravity measurement that normalises each reading (by ~12° here)
    t = np.arange(int(60.0 * FS)) / FS
    d = np.array([1.0, 0.0, 1.0]) / math.sqrt(2.0)
    R0 = Rotation.from_euler("xy", [10.0, -20.0], degrees=True)
    acc, gyr, q_true = synth(t, lambda _t: np.zeros(3), R0, bias=np.radians([0.3, -0.2, 0.1]),
                             gyr_noise=0.003, acc_noise=0.05, substeps=1,
                             acc_nav=lambda tt: d * 10.0 * math.sin(2 * math.pi * 1.5 * tt))
    r = run_batch(t, acc, gyr)
    err = inclination_deg(r.q_wxyz, q_true)
    assert not r.at_rest.any()
    # the start-up transient (bias unknown, no rest) stays bounded and dies out: no lasting bias. The
    # velocity swing of the oscillation weighs the gravity measurement down, so it takes ~40 s (0.34° max
    # over 40-45 s, 0.22° over the last 10 s)
    assert err.max() < 12.0
    assert err[t > 40.0].max() < 0.5, err[t > 40.0].max()
    assert err[t > 50.0].max() < 0.3, err[t > 50.0].max()


def _walk_like_case(seed: int = 4):
    """2 s at rest, then 28 s of a foot-like motion to the end: 1.1 Hz swings of ±1 rad/s and a
    horizontal velocity that sweeps 0 → 3 m/s and back every stride (so the mean linear acceleration
    over a window that starts at an arbitrary phase is far from zero)."""
    t = np.arange(int(30.0 * FS)) / FS
    f = 1.1

    def on(tt):
        return 0.0 if tt < 2.0 else min((tt - 2.0) / 0.5, 1.0)

    def w(tt):
        s = on(tt)
        ph = 2 * math.pi * f * tt
        return s * np.array([0.4 * math.sin(ph + 0.5), 1.0 * math.sin(ph), 0.3 * math.cos(0.5 * ph)])

    def a(tt):
        s = on(tt)
        ph = 2 * math.pi * f * tt
        # velocity 1.5 (1 − cos ph) m/s along x: acceleration 1.5·2πf sin ph
        return s * np.array([1.5 * 2 * math.pi * f * math.sin(ph), 0.0, 4.0 * math.sin(2 * ph)])

    return t, *synth(t, w, Rotation.from_euler("xy", [8.0, -5.0], degrees=True),
                     bias=np.radians([0.4, -0.3, 0.2]), acc_nav=a, gyr_noise=0.004, acc_noise=0.05,
                     seed=seed, substeps=2)


def test_smoother_is_not_worse_than_the_forward_filter_when_the_record_ends_in_motion():
    t, acc, gyr, q_true = _walk_like_case()
    fwd, sm, e_f, e_s = _forward_and_smoothed(t, acc, gyr, q_true)
    assert rms(e_s) <= rms(e_f), (rms(e_s), rms(e_f))
    # near the end, where a backward filter would have to start in the middle of the motion (a
    # backward pass whose gravity low-pass started there was 10x worse than forward over the last 5 s;
    # the RTS pass stays within the forward filter's error scale)
    end = t > t[-1] - 5.0
    assert rms(e_s[end]) <= 1.6 * rms(e_f[end]), (rms(e_s[end]), rms(e_f[end]))
    assert rms(e_s[end]) < 0.2
    # the last covariance step is the forward estimate itself
    assert inclination_deg(sm.q_wxyz[-2:-1], fwd.q_wxyz[-2:-1])[0] < 0.05


def test_smoother_corrections_are_continuous_across_covariance_steps():
    t, acc, gyr, q_true = _walk_like_case(seed=7)
    sm = run_batch(t, acc, gyr, smooth=True)
    # no jump at the 50 Hz covariance steps beyond the motion between samples: the sample-to-sample
    # change of the smoothed orientation matches the gyroscope's to within 0.02°
    rel = (to_rotation(sm.q_wxyz[:-1]).inv() * to_rotation(sm.q_wxyz[1:])).as_rotvec()
    gyr_step = 0.5 * (gyr[1:] + gyr[:-1]) / FS
    assert math.degrees(np.linalg.norm(rel - gyr_step, axis=1).max()) < 0.02


def _slow_sway(acc_nav):
    """3 s at rest, then a slow wobble (≤ 0.4 rad/s) with optional horizontal linear acceleration."""
    t = np.arange(int(60.0 * FS)) / FS

    def on(tt):
        return 0.0 if tt < 3.0 else min((tt - 3.0) / 1.0, 1.0)

    def w(tt):
        return on(tt) * np.array([0.3 * math.sin(0.9 * tt), 0.25 * math.sin(0.6 * tt + 1.0),
                                  0.4 * math.cos(0.5 * tt)])

    a = None if acc_nav is None else (lambda tt: on(tt) * acc_nav(tt))
    return t, *synth(t, w, Rotation.from_euler("xy", [5.0, -8.0], degrees=True),
                     bias=np.radians([0.2, -0.3, 0.1]), acc_nav=a, gyr_noise=0.004, acc_noise=0.05, seed=3,
                     substeps=2)


def test_motion_noise_follows_the_velocity_swing_of_slow_translations_and_spares_rotations():
    # slow horizontal translation (0.2 Hz and 0.13 Hz, ±1 m/s and ±0.8 m/s): the nav-frame low-pass errs
    # by up to ~2°, slowly; the velocity-swing noise term leans on the gyroscope there
    def slow(tt):
        return np.array([2 * math.pi * 0.2 * math.cos(2 * math.pi * 0.2 * tt),
                         0.8 * 2 * math.pi * 0.13 * math.sin(2 * math.pi * 0.13 * tt), 0.0])

    rms = lambda e, t: float(np.sqrt(np.mean(e[t > 5.0] ** 2)))  # noqa: E731
    off = FusionParams(acc_motion_gain=0.0)
    t, acc, gyr, q = _slow_sway(slow)
    e_on = rms(inclination_deg(run_batch(t, acc, gyr).q_wxyz, q), t)
    e_off = rms(inclination_deg(run_batch(t, acc, gyr, params=off).q_wxyz, q), t)
    assert e_on < 0.7 * e_off, (e_on, e_off)
    # pure rotation: no velocity swing, so the accelerometer keeps its weight (same accuracy)
    t, acc, gyr, q = _slow_sway(None)
    e_on = rms(inclination_deg(run_batch(t, acc, gyr).q_wxyz, q), t)
    e_off = rms(inclination_deg(run_batch(t, acc, gyr, params=off).q_wxyz, q), t)
    assert e_on < 1.05 * e_off and e_on < 0.3, (e_on, e_off)


def test_a_slow_onset_of_motion_is_not_learnt_as_bias():
    # 3 s at rest, then a wobble ramping up over 1 s: the rest detector still sees rest for ~0.5 s of the
    # onset (rates below its thresholds); those periods' mean rates are a turn, not the bias. Measured
    # at once they pulled the bias by 0.12°/s, which the filter then kept through the motion
    t, acc, gyr, _ = _slow_sway(None)
    r = run_batch(t, acc, gyr)
    assert r.at_rest[(t > 3.0) & (t < 3.4)].all()  # the onset the detector takes for rest
    err = np.abs(np.degrees(r.gyr_bias_rad_s) - [0.2, -0.3, 0.1])
    assert err[t > 3.5].max() < 0.03, err[t > 3.5].max(axis=0)


def _tapped(seed: int = 5):
    """12 s at rest, tilted; at 3, 5, 7 and 9 s a tap: four ringing samples of up to 150 m/s² (like the
    BROAD tapping trials) along a horizontal direction, whose sampled sum (0.35 m/s per tap) is a
    velocity change that did not happen."""
    t = np.arange(int(12.0 * FS)) / FS
    R0 = Rotation.from_euler("xy", [20.0, -10.0], degrees=True)
    acc, gyr, q_true = synth(t, lambda _t: np.zeros(3), R0, bias=np.radians([0.2, -0.1, 0.1]),
                             gyr_noise=0.002, acc_noise=0.02, seed=seed, substeps=1)
    ring = np.array([150.0, -100.0, 80.0, -60.0])
    d_sensor = R0.inv().apply([1.0, 0.0, 0.0])
    taps = [int(ts * FS) for ts in (3.0, 5.0, 7.0, 9.0)]
    for k in taps:
        acc[k:k + len(ring)] += ring[:, None] * d_sensor
    return t, acc, gyr, q_true, len(taps) * len(ring)


def test_shock_gate_keeps_taps_from_tilting_the_gravity_low_pass():
    # with rest detection off the gravity measurement is the nav-frame low-pass, as in motion
    t, acc, gyr, q_true, n_tap = _tapped()
    moving = FusionParams(rest_min_s=math.inf)
    gated = run_batch(t, acc, gyr, params=moving)
    ungated = run_batch(t, acc, gyr, params=dataclasses.replace(moving, acc_gate_sigma=0.0))
    e_gated = inclination_deg(gated.q_wxyz, q_true)[t > 2.0]
    e_ungated = inclination_deg(ungated.q_wxyz, q_true)[t > 2.0]
    assert e_ungated.max() > 0.6, e_ungated.max()  # what the taps do to the nav-frame average (1.7°)
    assert e_gated.max() < 0.3, e_gated.max()  # noise and the bias learnt without rest: ~0.2°
    # every ringing sample is gated, and hardly anything else
    assert n_tap <= gated.acc_gated <= n_tap + 4, gated.acc_gated
    assert ungated.acc_gated == 0
    # at rest the tilt is measured by each period's plain mean: a tap spoils one period, gated or not
    rest = run_batch(t, acc, gyr)
    rest_ungated = run_batch(t, acc, gyr, params=FusionParams(acc_gate_sigma=0.0))
    assert inclination_deg(rest.q_wxyz, q_true)[t > 2.0].max() < 0.1
    assert inclination_deg(rest_ungated.q_wxyz, q_true)[t > 2.0].max() < 0.2


def test_shock_gate_passes_sustained_and_oscillating_accelerations():
    # a vertical 5 m/s² oscillation at 1.5 Hz with a 15 m/s² step of 1 s along x on top: the step stands
    # out from the oscillation's spread by far less than the gate's 8 sigma
    t = np.arange(int(10.0 * FS)) / FS
    R0 = Rotation.from_euler("xy", [10.0, -20.0], degrees=True)

    def lin(tt):
        return np.array([15.0 if 4.0 <= tt < 5.0 else 0.0, 0.0, 5.0 * math.sin(2 * math.pi * 1.5 * tt)])

    acc, gyr, _ = synth(t, lambda _t: np.zeros(3), R0, gyr_noise=0.003, acc_noise=0.05, substeps=1,
                        acc_nav=lin)
    r = run_batch(t, acc, gyr)
    assert r.acc_gated == 0, r.acc_gated


def test_a_gated_shock_adds_attitude_uncertainty():
    # the gyroscope is shaken too: each gated sample adds (acc_gate_gyr_std_rad_s · dt)² to the tilt variance
    t, acc, gyr, _, _ = _tapped()
    k = int(3.0 * FS)  # first tap
    before, after = k - 2, k + 10  # the covariance steps around it (every 4 samples at 200 Hz)
    var = lambda r, i: float(r.cov[i, 0, 0])  # noqa: E731
    shaken = run_batch(t, acc, gyr)
    calm = run_batch(t, acc, gyr, params=FusionParams(acc_gate_gyr_std_rad_s=0.0))
    added = 4 * (FusionParams().acc_gate_gyr_std_rad_s / FS) ** 2  # four gated samples
    assert var(calm, after) < 1.1 * var(calm, before)
    assert var(shaken, after) - var(calm, after) > 0.5 * added, (var(shaken, after), var(calm, after), added)


def test_turns_with_a_gyro_scale_error_relevel_as_fast_as_a_full_correction_filter():
    # 30 s of turns about tilting axes (up to 1.2 rad/s, with pauses), no linear acceleration, the gyro
    # reading 1 % high: every turn tilts the estimate, the gravity low-pass reveals it only over
    # acc_lp_tau_s. Fed to the update as if it were the current tilt, the low-pass was followed by the
    # Kalman gain's own lag (RMSE 1.28°); with the lag as a state the filter re-levels about as fast as
    # VQF, whose full correction trusts the same 3 s low-pass completely (0.83° vs 0.78°).
    t = np.arange(int(30.0 * FS)) / FS

    def w(tt):
        return np.array([1.2 * math.sin(0.9 * tt) * (math.sin(0.23 * tt) > -0.3),
                         0.8 * math.sin(1.3 * tt + 1.0) * (math.sin(0.17 * tt) > 0.0),
                         0.5 * math.sin(0.4 * tt)])

    acc, gyr, q_true = synth(t, w, Rotation.identity(), gyr_noise=0.002, acc_noise=0.02, seed=1, substeps=4)
    gyr = 1.01 * gyr
    params = FusionParams(gyr_midpoint=False)  # synth reports the mean rate over each interval
    late = t > 5.0
    err = rms(inclination_deg(run_batch(t, acc, gyr, params=params).q_wxyz, q_true)[late])
    assert err < 1.0, err
    vqf = pytest.importorskip("vqf")
    q_vqf = vqf.VQF(1.0 / FS).updateBatch(np.ascontiguousarray(gyr), np.ascontiguousarray(acc))["quat6D"]
    ref = rms(inclination_deg(q_vqf, q_true)[late])
    assert err < 1.15 * ref, (err, ref)
