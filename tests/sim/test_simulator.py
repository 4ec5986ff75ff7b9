"""Physics and truth of the in-memory simulator (kinestream.sim.simulate)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinestream.conventions import ANGLE_COLUMNS, GRAVITY, JOINTS, SEGMENTS, all_joint_angles_deg
from kinestream.sim import SimulationError, random_subject, simulate
from kinestream.sim.motion import CHANNELS
from kinestream.sim.simulator import imu_kinematics, segment_kinematics


@pytest.fixture(scope="module")
def home_ideal():
    return simulate("home", 60.0, seed=5, noise=False)


@pytest.fixture(scope="module")
def treadmill():
    return simulate("treadmill", 30.0, seed=2)


def _rot(q_wxyz: np.ndarray) -> Rotation:
    return Rotation.from_quat(q_wxyz, scalar_first=True)


def test_accelerometer_norm_is_gravity_at_rest(treadmill):
    ideal = simulate("treadmill", 6.0, seed=2, noise=False)
    for seg in SEGMENTS:
        for res, tol in ((ideal, 1e-3), (treadmill, 0.05)):
            d = res.segments[seg]
            rest = (d.t_s > 0.2) & (d.t_s < 1.5)  # treadmill runs start with >= 2 s of standing
            norm = np.linalg.norm(d.acc_m_s2[rest], axis=1).mean()
            assert abs(norm - GRAVITY) < tol, (seg, norm)
    # the reading at rest points up in the sensor frame: f = R^T (0, 0, +g)
    d = ideal.segments["foot_r"]
    up = _rot(ideal.truth.imu_q["foot_r"][:50]).inv().apply([0.0, 0.0, GRAVITY])
    np.testing.assert_allclose(d.acc_m_s2[:50], up, atol=1e-3)


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (N, 4) quaternions, scalar last (scipy order)."""
    av, aw, bv, bw = a[:, :3], a[:, 3:], b[:, :3], b[:, 3:]
    return np.hstack([aw * bv + bw * av + np.cross(av, bv), aw * bw - np.sum(av * bv, 1, keepdims=True)])


def _prefix_products(steps: Rotation) -> Rotation:
    """P[i] = steps[0] * ... * steps[i] (parallel prefix scan, log2(N) vectorised passes)."""
    q = steps.as_quat()
    d = 1
    while d < len(q):
        q[d:] = _qmul(q[:-d], q[d:])
        d *= 2
    return Rotation.from_quat(q)


def test_gyro_integration_tracks_true_orientation(home_ideal):
    assert home_ideal.segments["pelvis"].t_s[-1] > 59.9
    for seg in SEGMENTS:
        d = home_ideal.segments[seg]
        q_true = _rot(home_ideal.truth.imu_q[seg])
        w_mid = 0.5 * (d.gyr_rad_s[1:] + d.gyr_rad_s[:-1]) * np.diff(d.t_s)[:, None]
        R = q_true[0] * _prefix_products(Rotation.from_rotvec(w_mid))
        err = np.degrees((q_true[1:].inv() * R).magnitude())
        assert err.max() < 1.0, seg
        # the check can fail: an uncorrected gyro bias of 0.03 deg/s breaks it within 60 s
        bias = 5e-4 * np.diff(d.t_s)[:, None] * np.array([0.6, 0.0, 0.8])
        R_bad = q_true[0] * _prefix_products(Rotation.from_rotvec(w_mid + bias))
        assert np.degrees((q_true[1:].inv() * R_bad).magnitude()).max() > 1.0
        assert np.abs(d.gyr_rad_s).max() > 0.3  # the motion does rotate every segment


def test_signals_are_exact_derivatives_of_the_motion(home_ideal):
    res = home_ideal
    t = np.linspace(10.0, 50.0, 400)
    h = 2.5e-4
    for seg in SEGMENTS:
        rot, pos, acc = imu_kinematics(res.motion, res.subject, seg, t)
        rot_m, pos_m, _ = imu_kinematics(res.motion, res.subject, seg, t - h)
        rot_p, pos_p, _ = imu_kinematics(res.motion, res.subject, seg, t + h)
        acc_fd = (pos_p - 2 * pos + pos_m) / h**2
        np.testing.assert_allclose(acc, acc_fd, atol=0.02)
        rel = Rotation.from_matrix(np.swapaxes(rot_m.R, 1, 2) @ rot_p.R).as_rotvec() / (2 * h)
        np.testing.assert_allclose(rot.w, rel, atol=2e-3)


def test_truth_angles_follow_the_conventions_formula(home_ideal):
    tr = home_ideal.truth
    frames = {seg: _rot(q).as_matrix() for seg, q in tr.segment_q.items()}
    np.testing.assert_allclose(all_joint_angles_deg(frames), tr.angles_deg, atol=1e-6)
    # and they are the clinical angles the motion was built from (the sign inversion is right)
    ch = home_ideal.motion.channels(tr.t_s)
    cols = [CHANNELS.index(c) for c in ANGLE_COLUMNS]
    np.testing.assert_allclose(np.degrees(ch[:, cols]), tr.angles_deg, atol=1e-6)
    # gait-shaped: knee flexion swings through > 45 deg while walking
    knee = tr.angles_deg[:, ANGLE_COLUMNS.index("knee_flexion_r")]
    assert knee.max() - knee.min() > 45.0


def test_segments_rigid_and_joint_centres_coincide(home_ideal):
    tr, subj = home_ideal.truth, home_ideal.subject
    jc = tr.joint_centres_m
    for side in ("r", "l"):
        thigh = np.linalg.norm(jc[f"knee_{side}"] - jc[f"hip_{side}"], axis=1)
        shank = np.linalg.norm(jc[f"ankle_{side}"] - jc[f"knee_{side}"], axis=1)
        np.testing.assert_allclose(thigh, subj.thigh_m)
        np.testing.assert_allclose(shank, subj.shank_m)
        # feet roughly on the floor: the ankle centre is near ankle height most of the time
        z = jc[f"ankle_{side}"][:, 2]
        assert 0.02 < np.percentile(z, 5) < 0.12 and np.percentile(z, 99) < 0.35
    np.testing.assert_allclose(np.linalg.norm(jc["hip_r"] - jc["hip_l"], axis=1), 2 * subj.hip_half_m)


def test_static_vectors_and_axes_are_the_true_calibration():
    res = simulate("calibration", 20.0, seed=8, noise=False, soft_tissue=False)
    tr = res.truth
    for joint in JOINTS:
        for seg in (joint.proximal, joint.distal):
            d = res.segments[seg]
            kin = segment_kinematics(res.motion, res.subject, d.t_s, (joint.distal,))
            centre = kin[joint.distal].p
            R_imu = _rot(tr.imu_q[seg]).as_matrix()
            key = f"{seg}/{joint.key}"
            np.testing.assert_allclose(tr.imu_p_m[seg] + R_imu @ tr.imu_to_joint_m[key], centre, atol=1e-9)
            R_seg = segment_kinematics(res.motion, res.subject, d.t_s, (seg,))[seg].rot.R
            np.testing.assert_allclose(R_imu @ tr.hinge_axis[key], R_seg[:, :, 0], atol=1e-9)


def test_mounts_are_plausible_and_not_aligned():
    spins = []
    for s in range(20):
        subj = random_subject(s)
        for seg, m in subj.mounts.items():
            np.testing.assert_allclose(m.R.T @ m.R, np.eye(3), atol=1e-12)
            assert np.linalg.det(m.R) > 0
            z = m.R[:, 2]  # skin normal in the segment frame
            if seg.startswith(("thigh", "shank")):
                lateral = 1.0 if seg.endswith("r") else -1.0
                ang = np.degrees(np.arctan2(z[1], lateral * z[0]))
                assert -13.0 < ang < 103.0, (seg, ang)  # lateral ... anterior
                spins.append(np.degrees(np.arccos(np.clip(m.R[2, 0], -1, 1))))  # IMU x vs long axis
            elif seg == "pelvis":
                assert z[1] < -0.7 and m.offset_m[1] < -0.07  # sacrum, facing backward
            else:
                assert z[2] > 0.8 and m.offset_m[1] > 0.03  # dorsum, facing up
    # arbitrary rotation about the skin normal: the IMU x axis takes any direction on the skin
    assert np.ptp(spins) > 140.0 and 45.0 < np.median(spins) < 135.0


def test_clocks_drift_and_offsets(treadmill):
    for seg, c in treadmill.clocks.items():
        d = treadmill.segments[seg]
        assert abs(c.drift_ppm) <= 30.0
        np.testing.assert_allclose(d.t_s, c.start_s + d.t_device_s / (1 + c.drift_ppm * 1e-6), atol=1e-12)
        assert np.all(np.diff(d.seq) == 1)
    assert treadmill.segments["pelvis"].t_s[0] == 0.0
    drifts = [c.drift_ppm for c in treadmill.clocks.values()]
    assert np.ptp(drifts) > 5.0 and len({c.tick_origin for c in treadmill.clocks.values()}) == 7
    hub = simulate("treadmill", 3.0, seed=2, protocol="khub")
    assert all(c.drift_ppm == 0.0 for c in hub.clocks.values())


def test_stride_variability_and_speed():
    res = simulate("treadmill", 60.0, seed=11, noise=False)
    strides = np.diff(res.motion.heel_strikes["r"])
    steady = strides[3:]
    assert 0.95 < steady.mean() < 1.3
    assert steady.std() > 0.002
    knee = res.truth.angles_deg[:, ANGLE_COLUMNS.index("knee_flexion_r")]
    hs = np.searchsorted(res.truth.t_s, res.motion.heel_strikes["r"][3:])
    peaks = [knee[a:b].max() for a, b in zip(hs[:-1], hs[1:], strict=True)]
    assert np.std(peaks) > 0.3  # stride-to-stride variability in shape, not only timing


def test_home_has_turns_pauses_and_sits(home_ideal):
    res = home_ideal
    ev = res.motion
    assert len(ev.turns) >= 1 and len(ev.sits) == 1
    q = res.truth.segment_q["pelvis"]
    yaw = np.unwrap(2 * np.arctan2(q[:, 3], q[:, 0]))  # pelvis heading (small tilt/roll)
    assert np.ptp(yaw) > np.radians(80)
    t = res.truth.t_s
    hip_z = res.truth.joint_centres_m["hip_r"][:, 2]
    for start, dur in ev.sits:
        seated = (t > start + 2.5) & (t < start + dur - 2.5)
        for col in ("hip_flexion_r", "knee_flexion_l"):
            assert res.truth.angles_deg[seated, ANGLE_COLUMNS.index(col)].min() > 70.0
        assert hip_z[seated].max() < np.percentile(hip_z, 90) - 0.25
    knee = res.truth.angles_deg[:, ANGLE_COLUMNS.index("knee_flexion_r")]
    for start, dur in ev.pauses + ev.sits:
        still = (t > start + 2.5) & (t < start + dur - 2.5)
        assert np.ptp(knee[still]) < 1.0  # nobody walks during a pause or while seated


def test_deterministic_per_seed():
    a = simulate("home", 8.0, seed=3, subject_seed=1)
    b = simulate("home", 8.0, seed=3, subject_seed=1)
    c = simulate("home", 8.0, seed=4, subject_seed=1)
    for seg in SEGMENTS:
        assert np.array_equal(a.segments[seg].acc_m_s2, b.segments[seg].acc_m_s2)
        assert np.array_equal(a.segments[seg].gyr_rad_s, b.segments[seg].gyr_rad_s)
    assert not np.array_equal(a.segments["pelvis"].acc_m_s2, c.segments["pelvis"].acc_m_s2)
    assert a.subject.height_m == c.subject.height_m  # same subject seed -> same subject


@pytest.mark.parametrize("kwargs", [dict(rate_hz=30.0), dict(rate_hz=1000.0), dict(protocol="can"),
                                    dict(duration_s=0.1)])
def test_bad_arguments_are_user_errors(kwargs):
    args = dict(kind="treadmill", duration_s=5.0) | kwargs
    with pytest.raises(SimulationError):
        simulate(**args)
    with pytest.raises(SimulationError, match="treadmill"):
        simulate("jogging", 5.0)
