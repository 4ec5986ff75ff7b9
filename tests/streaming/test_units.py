"""Small parts of the streaming path: grid assembly, warm-up arrays, drift detector, hip-rotation
factor, state store."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinestream.conventions import ANGLE_COLUMNS, SEGMENTS
from kinestream.estimator import frames
from kinestream.estimator.hip_rotation import HipRotationAnchor, hip_rotation_factor, hip_rotation_rad
from kinestream.estimator.streaming import _FRAME_ROWS, StreamingEstimator, angles_deg
from kinestream.estimator.warmup import WARMUP_MISSING_MAX, held_axis_sigma, warmup_data, warmup_slice
from kinestream.grid import FusionStage, GridAssembler
from kinestream.records import GridStep, ImuSample, SampleFlag
from kinestream.state_store import StateStore


def _s(seg: str, t: float, v: float, flags=SampleFlag.NONE) -> ImuSample:
    return ImuSample(seg, t, t, np.full(3, v), np.full(3, -v), 0, flags)


def test_grid_interpolates_other_imus_to_pelvis_times():
    g = GridAssembler()
    out = []
    for k in range(5):
        t = k * 0.005
        out += g.push(_s("pelvis", t, t), 0.0)
        for seg in SEGMENTS[1:]:
            out += g.push(_s(seg, t + 0.002, t + 0.002), 0.0)  # 2 ms late clocks
    assert [round(r.t_s, 4) for r in out] == [0.0, 0.005, 0.01, 0.015, 0.02]
    for r in out[1:]:  # (the first step has no earlier sample to interpolate from: nearest value)
        # linear signals: interpolation is exact at the pelvis time
        assert np.allclose(r.acc[1:], r.t_s) and np.allclose(r.gyr[1:], -r.t_s)
        assert r.stale == ()


def test_grid_holds_a_silent_imu_and_skips_invalid_samples():
    g = GridAssembler(max_wait_s=0.05)
    out = []
    for k in range(40):
        t = k * 0.005
        out += g.push(_s("pelvis", t, 1.0), 0.0)
        for seg in SEGMENTS[1:]:
            if seg == "foot_l" and t > 0.05:
                continue  # foot_l goes silent
            out += g.push(_s(seg, t, 2.0), 0.0)
    out += g.push(_s("thigh_r", 1.0, 5.0, SampleFlag.INVALID), 0.0)
    assert g.skipped == 1
    assert len(out) >= 25  # the grid did not stall behind the silent IMU
    assert any("foot_l" in r.stale for r in out)
    assert np.allclose(out[-1].acc[SEGMENTS.index("foot_l")], 2.0)  # last value held


def test_grid_runs_on_another_imu_while_the_pelvis_is_silent():
    g = GridAssembler(max_wait_s=0.05)
    out = []
    for k in range(100):
        t = k * 0.005
        for seg in SEGMENTS:
            if seg == "pelvis" and 0.2 <= t < 0.3:
                continue  # the pelvis is out for 0.1 s
            out += g.push(_s(seg, t, t), 0.0)
    times = np.array([r.t_s for r in out])
    assert np.all(np.diff(times) > 0) and times[-1] > 0.45
    assert np.allclose(np.diff(times), 0.005)  # one step per sample period throughout: no step lost
    assert g.reference == "pelvis" and g.reference_switches == 2  # away and back
    out_span = [r for r in out if 0.26 <= r.t_s < 0.3]
    assert out_span and all(r.stale == ("pelvis",) for r in out_span)
    assert all(r.stale == () for r in out if r.t_s >= 0.3 or r.t_s < 0.2)
    for r in out_span:
        assert np.allclose(r.acc[1:], r.t_s)  # the other IMUs are measurements, not held values


def test_fusion_stage_names_an_imu_absent_from_the_start_and_runs_the_others():
    g = GridAssembler(max_wait_s=0.05)
    fusion = FusionStage()
    fused = []
    for k in range(60):
        t = k * 0.005
        for seg in SEGMENTS:
            if seg == "shank_r":
                continue  # never sends anything
            for r in g.push(ImuSample(seg, t, t, np.array([0.0, 0.0, 9.81]), np.zeros(3), k), 0.0):
                fused.append((r, fusion.update(r)))
    assert len(fused) > 40
    for r, (R, b, missing) in fused:
        assert missing == ("shank_r",) and "shank_r" in r.stale
        i = SEGMENTS.index("shank_r")
        assert np.array_equal(R[i], np.eye(3)) and np.array_equal(b[i], np.zeros(3))  # placeholder rows
        others = [j for j in range(len(SEGMENTS)) if j != i]
        assert np.allclose(R[others][:, 2, 2], 1.0, atol=1e-6)  # level sensors: z up


def test_held_axes_ankles_as_the_offline_solve_knees_and_hip_looser():
    """The smoother holds a calibration's ankle axes (the ankles' shank-frame x axes) with the
    offline solve's prior, the knee and hip axes with the looser streaming one."""
    from kinestream.estimator import keys as K
    from kinestream.estimator.noise import NoiseParams

    nz = NoiseParams()
    assert nz.axis_prior_sigma_hinge_calibrated < nz.axis_prior_sigma_calibrated
    for name in K.AXES:
        tight = name.startswith("ankle")
        assert held_axis_sigma(name, nz) == (nz.axis_prior_sigma_hinge_calibrated if tight
                                             else nz.axis_prior_sigma_calibrated), name


def test_warmup_data_bridges_short_gaps_and_names_imus_missing_too_long():
    """A warm-up IMU missing from a few steps is bridged by interpolation; one missing from more
    than WARMUP_MISSING_MAX of the steps is absent. The fusion gyro bias is the median over the
    steps where the IMU was present."""
    n = 200
    steps = []
    for k in range(n):
        t = 0.005 * k
        acc = np.tile([0.0, 0.0, 9.81], (7, 1)) + t  # linear in time: interpolation is exact
        gyr = np.tile([1.0, 0.0, 0.0], (7, 1)) * t
        bias = np.full((7, 3), 0.01)
        missing = []
        if 50 <= k < 55:
            missing.append("shank_r")  # 2.5 % of the steps
            acc[3], gyr[3], bias[3] = 1e3, 1e3, 5.0  # placeholder rows: never to be used
        if k >= n - int(n * (WARMUP_MISSING_MAX + 0.05)):
            missing.append("foot_l")
        steps.append(GridStep(t, acc, gyr, np.tile(np.eye(3), (7, 1, 1)), bias, missing=tuple(missing)))
    d = warmup_data(steps)
    assert d.absent == frozenset({"foot_l"})
    assert d.rate == pytest.approx(200.0)
    assert np.allclose(d.acc["shank_r"][50:55], d.t[50:55, None] + [0.0, 0.0, 9.81])
    assert np.allclose(d.gyr["shank_r"][50:55, 0], d.t[50:55])
    assert np.allclose(d.bias["shank_r"], 0.01) and np.allclose(d.gyr_c["pelvis"], d.gyr["pelvis"] - 0.01)
    tail = warmup_slice(d, 120)
    assert len(tail.t) == n - 120 and np.array_equal(tail.acc["pelvis"], d.acc["pelvis"][120:])


def test_hip_anchor_holds_the_mean_since_calibration_and_reports_a_trend():
    anchor = HipRotationAnchor(window_s=30.0, threshold_deg_s=0.05, min_s=3.0)
    rng = np.random.default_rng(0)
    assert not anchor.active("r") and not anchor.active("l")
    for t in np.arange(0, 40, 0.1):
        osc = 5.0 * math.sin(2 * math.pi * t / 1.1)
        anchor.push(float(t), {"r": 4.0 + osc + 0.2 * t + rng.normal(0, 0.3),
                               "l": -3.0 + osc + rng.normal(0, 0.3)})
        if t < 2.9:
            assert not anchor.active("r")
    assert anchor.active("r") and anchor.active("l")
    # target: the mean of everything since the start (not of the last window), so a drift cannot
    # drag the level along
    assert anchor.target_deg["l"] == pytest.approx(-3.0, abs=0.3)
    assert anchor.target_deg["r"] == pytest.approx(4.0 + 0.2 * 20.0, abs=0.6)
    # residual-drift monitor
    assert anchor.drifting["r"] and not anchor.drifting["l"]
    assert anchor.slope_deg_s["r"] == pytest.approx(0.2, abs=0.02)
    h = anchor.summary()
    assert h["drift_episodes"] >= 1 and h["target_deg"]["l"] == pytest.approx(-3.0, abs=0.3)
    # values that wrap at ±180 are unwrapped before averaging
    wrap = HipRotationAnchor(min_s=0.0)
    for t, v in enumerate([179.0, -179.0, 179.5, -178.5]):
        wrap.push(float(t), {"r": v})
    assert wrap.target_deg["r"] == pytest.approx(180.25, abs=1e-9)


def test_streaming_angles_match_the_offline_angles_with_the_ankle_shank_frames():
    rng = np.random.default_rng(3)
    R = Rotation.random(4 * 7, random_state=rng).as_matrix().reshape(4, 7, 3, 3)
    M = Rotation.random(len(_FRAME_ROWS), random_state=rng).as_matrix()
    offline = frames.joint_angles_deg({s: R[:, i] for i, s in enumerate(SEGMENTS)},
                                      dict(zip(_FRAME_ROWS, M, strict=True)))
    np.testing.assert_allclose(angles_deg(R, M), offline, atol=1e-9)
    # the ankles' shank frames matter (rows 7, 8), and only for the ankle columns
    M2 = M.copy()
    M2[7:] = M[[SEGMENTS.index("shank_r"), SEGMENTS.index("shank_l")]]
    changed = np.any(np.abs(angles_deg(R, M2) - angles_deg(R, M)) > 1e-6, axis=0)
    assert [c for c, ch in zip(ANGLE_COLUMNS, changed, strict=True) if ch] == [
        c for c in ANGLE_COLUMNS if c.startswith("ankle")]


def test_foot_frames_follow_their_ankle_shank_frames():
    """When the smoother refines an ankle's shank frame, the foot frame follows it: at the pose it
    was made at, the ankle angles stay zero (held, they would take the shank frame's change)."""
    rng = np.random.default_rng(8)
    M_old = Rotation.random(len(_FRAME_ROWS), random_state=rng).as_matrix()
    R = Rotation.random(7, random_state=rng).as_matrix()[None]  # one pose, IMU -> nav
    sh, ft = SEGMENTS.index("shank_r"), SEGMENTS.index("foot_r")
    ankle_row = _FRAME_ROWS.index(frames.ANKLE_SHANK["r"])
    # the foot frame: the ankle's shank frame carried into the foot IMU at this pose
    M_old[ft] = R[0, ft].T @ R[0, sh] @ M_old[ankle_row]
    est = StreamingEstimator()
    est._foot_M = {"foot_r": M_old[ft].copy()}
    M_new = M_old.copy()
    M_new[ankle_row] = Rotation.from_rotvec([0.02, -0.05, 0.04]).as_matrix() @ M_old[ankle_row]
    est._M = M_new.copy()
    est._carry_feet(M_old)
    cols = [ANGLE_COLUMNS.index(f"ankle_{d}_r") for d in ("dorsiflexion", "inversion", "rotation")]
    np.testing.assert_allclose(angles_deg(R, est._M)[0, cols], 0.0, atol=1e-9)
    np.testing.assert_allclose(est.foot_frames["foot_r"], est._M[ft])
    held = M_new.copy()
    held[ft] = M_old[ft]
    assert np.abs(angles_deg(R, held)[0, cols]).max() > 1.0


def test_hip_rotation_matches_the_angle_table_and_the_factor_pulls_it():
    R = Rotation.random(7, random_state=4).as_matrix()
    M = Rotation.random(9, random_state=5).as_matrix()
    a = angles_deg(R[None], M)[0]
    for side, seg, sign in (("r", 1, 1.0), ("l", 2, -1.0)):
        assert math.degrees(hip_rotation_rad(R[0], R[seg], M[0], M[seg], sign)) == pytest.approx(
            a[ANGLE_COLUMNS.index(f"hip_rotation_{side}")], abs=1e-9)
    # a tiny graph: the thigh pose is free except for the soft prior toward a 10 deg lower rotation
    kp, kt = gtsam.symbol("x", 0), gtsam.symbol("x", 1)
    ie0 = hip_rotation_rad(R[0], R[1], M[0], M[1], 1.0)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(kp, gtsam.Pose3(gtsam.Rot3(R[0]), np.zeros(3)),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
    graph.add(gtsam.PriorFactorPose3(kt, gtsam.Pose3(gtsam.Rot3(R[1]), np.zeros(3)),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1.0)))
    graph.add(hip_rotation_factor(kp, kt, M[0], M[1], 1.0, ie0 - math.radians(10.0), math.radians(0.5)))
    v = gtsam.Values()
    v.insert(kp, gtsam.Pose3(gtsam.Rot3(R[0]), np.zeros(3)))
    v.insert(kt, gtsam.Pose3(gtsam.Rot3(R[1]), np.zeros(3)))
    res = gtsam.LevenbergMarquardtOptimizer(graph, v).optimize()
    ie1 = hip_rotation_rad(R[0], res.atPose3(kt).rotation().matrix(), M[0], M[1], 1.0)
    assert math.degrees(ie0 - ie1) == pytest.approx(10.0, abs=0.3)


def test_state_store_round_trip_and_corrupt_file(tmp_path):
    store = StateStore(tmp_path / "st")
    assert store.load() is None
    store.save({"schema": "x", "vectors_m": {"a": [1.0, 2.0, 3.0]}})
    assert store.load()["vectors_m"]["a"] == [1.0, 2.0, 3.0]
    assert not list((tmp_path / "st").glob("*.tmp"))
    store.path.write_text("{ not json")
    assert store.load() is None


def test_the_window_stays_conditioned_without_periodic_restarts(tmp_path):
    """The body's absolute position is a gauge: anchored only at the first keyframe, its variance
    grows until iSAM2's factorisation fails ("indeterminate system"; with a 3 s lag about 11 s after
    the anchor, with 2 s about 42 s). The per-keyframe position gauge prior keeps the window
    conditioned: a 24 s walk streams without a numerical failure or a restart."""
    from kinestream.estimator.streaming import StreamingEstimator, StreamingOptions
    from kinestream.pipeline import Pipeline
    from kinestream.sim import simulate, write_recording
    from kinestream.sources import open_recording

    write_recording(simulate("treadmill", 24.0, seed=4), tmp_path)
    est = StreamingEstimator(StreamingOptions(selfcal_s=5.0, lag_s=3.0, keyframe_rate_hz=10.0,
                                              quality_every_s=3.0))
    Pipeline(open_recording(tmp_path / "recording.kcap"), est, []).run()
    assert est.updates > 150
    assert est.failures == 0 and est.restarts == 0


def test_a_lag_shorter_than_a_marginalisation_block_is_refused():
    from kinestream.estimator.streaming import StreamingOptions

    with pytest.raises(ValueError, match="at least one marginalisation block"):
        StreamingOptions(lag_s=1.5, marginalize_every_s=2.0)
