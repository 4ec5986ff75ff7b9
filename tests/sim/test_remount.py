"""Re-drawn mountings, sensor slips and doffing/donning joins of the simulator."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinestream.conventions import GRAVITY, SEGMENTS
from kinestream.sim import random_subject, simulate
from kinestream.sim.donning import remount_recording
from kinestream.sim.simulator import Slip, imu_kinematics


def test_mounting_seed_redraws_only_the_mountings():
    a, b = random_subject(7), random_subject(7, mounting_seed=21)
    for name in ("height_m", "thigh_m", "shank_m", "hip_half_m", "ankle_height_m", "pelvic_tilt_rad"):
        assert getattr(a, name) == getattr(b, name)
    for seg in SEGMENTS:
        turn = np.degrees(Rotation.from_matrix(a.mounts[seg].R.T @ b.mounts[seg].R).magnitude())
        assert turn > 5.0, seg  # every sensor is strapped on differently
    assert random_subject(7, mounting_seed=21).mounts["thigh_r"].offset_m.tolist() == \
        b.mounts["thigh_r"].offset_m.tolist()
    # same seed and subject seed: the same motion (truth angles), other sensor signals
    r1 = simulate("treadmill", 3.0, seed=4, subject_seed=7)
    r2 = simulate("treadmill", 3.0, seed=4, subject_seed=7, mounting_seed=21)
    np.testing.assert_array_equal(r1.truth.angles_deg, r2.truth.angles_deg)
    g1 = r1.segments["thigh_r"].acc_m_s2.mean(axis=0)
    g2 = r2.segments["thigh_r"].acc_m_s2.mean(axis=0)
    assert np.linalg.norm(g1 - g2) > 1.0  # gravity seen along other IMU axes


def test_slip_profile_and_signals_are_exact_derivatives():
    slip = Slip("thigh_r", 2.0, np.radians(25.0), 0.5)
    a, r, q = slip.profile(np.array([1.0, 2.0, 2.25, 2.5, 3.0]))
    np.testing.assert_allclose(a, np.radians([0.0, 0.0, 12.5, 25.0, 25.0]), atol=1e-12)
    assert r[0] == r[-1] == 0.0 and r[2] > 0.0
    res = simulate("treadmill", 4.0, seed=2, noise=False, slips=(slip,))
    t = np.linspace(1.8, 2.7, 300)
    h = 2.5e-4
    rot, pos, acc = imu_kinematics(res.motion, res.subject, "thigh_r", t, slips=(slip,))
    rot_m, pos_m, _ = imu_kinematics(res.motion, res.subject, "thigh_r", t - h, slips=(slip,))
    rot_p, pos_p, _ = imu_kinematics(res.motion, res.subject, "thigh_r", t + h, slips=(slip,))
    np.testing.assert_allclose(acc, (pos_p - 2 * pos + pos_m) / h**2, atol=0.02)
    rel = Rotation.from_matrix(np.swapaxes(rot_m.R, 1, 2) @ rot_p.R).as_rotvec() / (2 * h)
    np.testing.assert_allclose(rot.w, rel, atol=2e-3)
    # after the slip the sensor sits turned by 25 deg about the segment's long axis
    plain, _, _ = imu_kinematics(res.motion, res.subject, "thigh_r", np.array([3.0]))
    moved, _, _ = imu_kinematics(res.motion, res.subject, "thigh_r", np.array([3.0]), slips=(slip,))
    seg_R = plain.R[0] @ res.subject.mounts["thigh_r"].R.T  # segment -> nav
    turn = seg_R.T @ moved.R[0] @ (seg_R.T @ plain.R[0]).T  # in segment coordinates
    rv = Rotation.from_matrix(turn).as_rotvec()
    np.testing.assert_allclose(rv, [0.0, 0.0, np.radians(25.0)], atol=1e-4)  # (soft tissue in seg_R)
    # other segments are untouched
    plain_run = simulate("treadmill", 4.0, seed=2, noise=False)
    np.testing.assert_array_equal(res.segments["shank_r"].gyr_rad_s, plain_run.segments["shank_r"].gyr_rad_s)


def test_remount_recording_joins_with_a_still_pause():
    a = simulate("treadmill", 3.0, seed=1, subject_seed=5)
    b = simulate("treadmill", 2.0, seed=2, subject_seed=5, mounting_seed=9)
    rm = remount_recording(a, b, still_s=6.0, seed=3, handling_s=2.0)
    lo, hi = rm.still
    assert hi - lo == pytest.approx(6.0, abs=0.01)
    for seg in SEGMENTS:
        d = rm.recording.segments[seg]
        assert np.all(np.diff(d.t_s) > 0) and np.all(np.diff(d.seq) == 1), seg
        assert np.all(np.diff(d.t_device_s) > 0), seg
        pause = (d.t_s > lo + 2.01) & (d.t_s < hi - 2.01)  # lying on the table
        assert pause.sum() > 350
        np.testing.assert_allclose(np.linalg.norm(d.acc_m_s2[pause].mean(axis=0)), GRAVITY, atol=0.1)
        assert np.linalg.norm(d.gyr_rad_s[pause].mean(axis=0) - a.truth.gyr_bias_rad_s[seg][-1]) < 2e-3
        # the gyroscope measures the handling: integrating it from the last orientation on the body
        # to the first of the second recording crosses the pause within the noise
        q0 = Rotation.from_quat(a.truth.imu_q[seg][-1], scalar_first=True)
        q1 = Rotation.from_quat(b.truth.imu_q[seg][0], scalar_first=True)
        span = (d.t_s > a.segments[seg].t_s[-1] - 1e-9) & (d.t_s < hi + b.segments[seg].t_s[0] + 1e-9)
        idx = np.flatnonzero(span)
        w = d.gyr_rad_s[idx[:-1]] - a.truth.gyr_bias_rad_s[seg][-1]
        R = q0
        for wi, dt in zip(w, np.diff(d.t_s[idx]), strict=True):
            R = R * Rotation.from_rotvec(wi * dt)
        assert np.degrees((R.inv() * q1).magnitude()) < 3.0, seg
    inside = (rm.t_s >= lo) & (rm.t_s < hi)
    assert np.isnan(rm.angles_deg[inside]).all() and np.isfinite(rm.angles_deg[~inside]).all()
    np.testing.assert_array_equal(rm.angles_deg[rm.t_s >= hi], b.truth.angles_deg)
