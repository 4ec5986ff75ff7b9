"""Donning / doffing and sensor slip: detection logic, mounting comparison, and the streaming re-calibration.

The default tests exercise the pure logic (:mod:`kinestream.estimator.recalibration`, the slip
monitor's statistic on synthetic rates among it) and one re-identification on a simulated walk with
a slipped thigh sensor. The end-to-end demonstrations through the pipeline (minutes of data) are
``slow``: a normal walk never triggers, a re-donning after a pause is detected and re-calibrated
back to the accuracy before, a slipped thigh sensor is flagged by the slip monitor within seconds
and only its joints are re-calibrated, and the shared recordings never trigger.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kinestream.conventions import ANGLE_COLUMNS, SEGMENTS
from kinestream.estimator.mounting_watch import MountingWatch
from kinestream.estimator.recalibration import (
    SEGMENT_AXES,
    SEGMENT_VECTORS,
    DonningDetector,
    Identified,
    RecalibrationOptions,
    SlipMonitor,
    StepBuffer,
    compare_mountings,
    hinge_terms,
    identify,
    mounting_frame,
    segment_kind,
    suspects_of,
)
from kinestream.records import GridStep


# ------------------------------------------------------------------------------------ helpers
def truth_statics(res) -> tuple[dict, dict, np.ndarray]:
    """Simulator truth as estimator statics: vectors (keys.VECTORS names), axes (keys.AXES), pelvis up."""
    vec = {k.replace("/", ">"): np.asarray(v, float) for k, v in res.truth.imu_to_joint_m.items()}
    axes = {}
    for k, v in res.truth.hinge_axis.items():
        seg, joint = k.split("/")
        axes["hip@pelvis" if seg == "pelvis" else f"{joint}@{seg}"] = np.asarray(v, float)
    up = res.subject.mounts["pelvis"].R.T @ np.array([0.0, 0.0, 1.0])
    return vec, axes, up


def as_identified(vec, axes, up, quality=None) -> Identified:
    eye = np.broadcast_to(np.eye(3), (7, 3, 3)).copy()
    return Identified(dict(vec), dict(axes), up, {}, eye, eye, frozenset(), 0.0, quality=dict(quality or {}))


def turned(vec, axes, seg: str, Q: np.ndarray) -> tuple[dict, dict]:
    """Statics with IMU ``seg`` turned by Q (IMU frame) about its own origin: its vectors/axes -> Q^T x."""
    v2, a2 = dict(vec), dict(axes)
    for n in SEGMENT_VECTORS[seg]:
        v2[n] = Q.T @ vec[n]
    for n in SEGMENT_AXES[seg]:
        a2[n] = Q.T @ axes[n]
    return v2, a2


def grid_steps(source):
    """(t, acc, gyr, R_fused, gyr_bias, missing) of a sample source through the pipeline's grid and fusion."""
    from kinestream.grid import FusionStage, GridAssembler

    grid, fusion = GridAssembler(), FusionStage()
    for s in source:
        for r in grid.push(s, 0.0):
            fu = fusion.update(r)
            if fu is not None:
                yield r.t_s, r.acc, r.gyr, fu[0], fu[1], fu[2]


@pytest.fixture(scope="module")
def subject_statics():
    from kinestream.sim import simulate

    return truth_statics(simulate("treadmill", 1.0, seed=3))


# ------------------------------------------------------------------------------------ detector
def _feed(det, t0, dur, rate_hz, rates, acc) -> list[tuple[float, str]]:
    out = []
    for k in range(int(dur * rate_hz)):
        t = t0 + k / rate_hz
        r = rates(t) if callable(rates) else rates
        ev = det.push(t, np.full(7, r), acc)
        if ev:
            out.append((t, ev))
    return out


def test_donning_detector_needs_long_rest_then_movement():
    o = RecalibrationOptions(doff_min_s=60.0, don_motion_s=1.0)
    det = DonningDetector(o)
    g = np.tile([0.0, 0.0, 9.81], (7, 1))
    walk = lambda t: 2.0 * abs(math.sin(3.0 * t))  # noqa: E731  (peaks of 2 rad/s)
    assert _feed(det, 0.0, 10.0, 50.0, walk, g) == []
    # standing still for 40 s (< doff_min_s): nothing
    assert _feed(det, 10.0, 40.0, 50.0, 0.02, g) == []
    assert _feed(det, 50.0, 5.0, 50.0, walk, g) == []
    # standing while swaying (rates above the rest threshold) for 2 min: nothing either
    assert _feed(det, 55.0, 120.0, 50.0, 0.15, g) == []
    # lying still: doffed once, after doff_min_s
    ev = _feed(det, 175.0, 100.0, 50.0, 0.01, g)
    assert [e for _, e in ev] == ["doffed"] and ev[0][0] == pytest.approx(235.0, abs=0.05)
    assert det.off
    # a bump shorter than don_motion_s (a sensor knocked on the table) is no donning
    assert _feed(det, 275.0, 0.5, 50.0, 2.0, g) == []
    assert _feed(det, 275.5, 10.0, 50.0, 0.01, g) == []
    ev = _feed(det, 285.5, 5.0, 50.0, walk, g)
    assert [e for _, e in ev] == ["donned"] and 286.3 < ev[0][0] < 288.0
    assert not det.off and (det.doffings, det.donnings) == (1, 1)


def test_donning_detector_rest_needs_a_steady_specific_force():
    """Slow rates while the specific force keeps changing (carried about) is not rest."""
    det = DonningDetector(RecalibrationOptions(doff_min_s=20.0))
    evs = []
    for k in range(50 * 60):
        t = k / 50.0
        acc = np.tile([0.0, 2.0 * math.sin(2.0 * t), 9.81], (7, 1))
        evs += [det.push(t, np.full(7, 0.02), acc)]
    assert not any(evs)
    # IMUs without data do not count: one IMU moving but missing does not stop the rest
    det = DonningDetector(RecalibrationOptions(doff_min_s=20.0))
    present = np.ones(7, bool)
    present[3] = False
    rates = np.full(7, 0.01)
    rates[3] = 5.0
    evs = [det.push(k / 50.0, rates, np.tile([0.0, 0.0, 9.81], (7, 1)), present) for k in range(50 * 25)]
    assert evs.count("doffed") == 1


def test_mounting_watch_flags_every_joint_from_doffing_until_the_donning_check():
    """The watch on its own: all angle columns flagged while the sensors are off and while the
    donning is checked, with the health counters; nothing flagged before."""
    o = RecalibrationOptions(doff_min_s=20.0, don_motion_s=1.0, buffer_s=10.0, buffer_rate_hz=50.0)
    watch = MountingWatch(o)
    assert watch.health()["doffings"] == 0 and not watch.cols.any()
    watch.start(200.0, 0.0, frozenset(), None)
    assert watch.every == 4
    g = np.tile([0.0, 0.0, 9.81], (7, 1))
    R = np.tile(np.eye(3), (7, 1, 1))

    def feed(t0: float, dur: float, rate: float) -> None:
        for k in range(int(dur * 50.0)):
            t = t0 + k / 50.0
            gyr = np.tile([rate * abs(math.sin(3.0 * t)) if rate > 0.1 else rate, 0.0, 0.0], (7, 1))
            assert watch.push(GridStep(t, g, gyr, R, np.zeros((7, 3)))) is None

    feed(0.0, 5.0, 2.0)  # movement, no reference yet: the buffer is not full, no check
    assert not watch.cols.any() and watch.health()["mounting_checks"] == 0
    feed(5.0, 30.0, 0.01)  # at rest: doffed after 20 s
    h = watch.health()
    assert h["sensors_off"] and h["doffings"] == 1 and watch.cols.all()
    feed(35.0, 3.0, 2.0)  # moving again: a donning, every IMU suspected until it is checked
    h = watch.health()
    assert not h["sensors_off"] and h["donnings"] == 1 and h["pending"] == "donning"
    assert h["suspects"] == sorted(SEGMENTS) and watch.cols.all()


# ------------------------------------------------------------------------------------ buffer
def test_step_buffer_is_bounded_decimated_and_in_time_order():
    buf = StepBuffer(buffer_s=2.0, rate_hz=100.0, grid_rate_hz=200.0, motion_rate_rad_s=1.0)
    assert buf.every == 2 and buf.n == 200
    eye = np.broadcast_to(np.eye(3), (7, 3, 3))
    for k in range(1000):
        t = k / 200.0
        gyr = np.full((7, 3), 1.0 if t >= 4.0 else 0.0)
        buf.push(t, np.zeros((7, 3)), gyr, eye, np.zeros(7, bool), np.full((7, 3), 0.01 * (k % 3)))
    t, acc, gyr, R, missing = buf.arrays()
    np.testing.assert_allclose(buf.median_bias(), 0.01)
    assert len(buf) == 200 and buf.full and t.shape == (200,) and R.shape == (200, 7, 3, 3)
    assert np.all(np.diff(t) == pytest.approx(0.01))
    assert t[-1] == pytest.approx(999 / 200.0 - 0.005, abs=0.006) and buf.span_s == pytest.approx(1.99)
    assert buf.moving_fraction() == pytest.approx(0.5, abs=0.01)  # rate norm sqrt(3) > 1 from 4 s on
    buf.clear()
    assert len(buf) == 0 and not buf.full and buf.moving_fraction() == 0.0


# ------------------------------------------------------------------------------------ comparison
def test_mounting_comparison_is_invariant_and_names_the_moved_imu(subject_statics):
    vec, axes, up = subject_statics
    o = RecalibrationOptions()
    ref = as_identified(vec, axes, up)
    same = compare_mountings(vec, axes, up, ref, o)
    assert same.changed == frozenset() and max(same.angle_deg.values()) < 1e-6
    for seg, deg in (("thigh_r", 25.0), ("shank_l", 20.0), ("foot_r", 30.0), ("pelvis", 40.0)):
        axis = np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81])
        Q = Rotation.from_rotvec(np.radians(deg) * axis).as_matrix()
        v2, a2 = turned(vec, axes, seg, Q)
        up2 = Q.T @ up if seg == "pelvis" else up
        cmp = compare_mountings(vec, axes, up, as_identified(v2, a2, up2), o)
        assert cmp.changed == frozenset({seg}), (seg, cmp.angle_deg)
        assert cmp.angle_deg[seg] == pytest.approx(deg, abs=1e-6)
        assert max(a for s, a in cmp.angle_deg.items() if s != seg) < 1e-6
    # the threshold is per segment kind: 8 deg is a change for a thigh (7), not for a foot (15)
    Q = Rotation.from_rotvec(np.radians(8.0) * np.array([0.0, 0.6, 0.8])).as_matrix()
    for seg, changed in (("thigh_l", {"thigh_l"}), ("foot_l", set())):
        v2, a2 = turned(vec, axes, seg, Q)
        assert compare_mountings(vec, axes, up, as_identified(v2, a2, up), o).changed == changed, seg
    # 4 deg on a shank: no change, but more than half its threshold (a check re-confirms that)
    Q = Rotation.from_rotvec(np.radians(4.0) * np.array([0.0, 0.6, 0.8])).as_matrix()
    v2, a2 = turned(vec, axes, "shank_r", Q)
    cmp = compare_mountings(vec, axes, up, as_identified(v2, a2, up), o)
    assert cmp.changed == frozenset() and cmp.beyond(o, 0.5) == frozenset({"shank_r"})
    assert cmp.beyond(o, 0.9) == frozenset()
    # a sensor moved 8 cm up the shank (no turn): the shift test
    v2 = dict(vec)
    k = axes["knee_r@shank_r"]
    long_axis = vec["shank_r>knee_r"] - vec["shank_r>ankle_r"]
    d = long_axis - (long_axis @ k) * k
    d = 0.08 * d / np.linalg.norm(d)
    for n in SEGMENT_VECTORS["shank_r"]:
        v2[n] = vec[n] - d
    cmp = compare_mountings(vec, axes, up, as_identified(v2, axes, up), o)
    assert cmp.changed == frozenset({"shank_r"}) and cmp.shift_m["shank_r"] == pytest.approx(0.08, abs=1e-9)


def test_mounting_frame_turns_with_the_sensor(subject_statics):
    vec, axes, up = subject_statics
    Q = Rotation.from_rotvec([0.2, -0.1, 0.3]).as_matrix()
    for seg in SEGMENTS:
        v2, a2 = turned(vec, axes, seg, Q)
        F0 = mounting_frame(seg, vec, axes, up)
        F1 = mounting_frame(seg, v2, a2, Q.T @ up if seg == "pelvis" else up)
        np.testing.assert_allclose(F1, Q.T @ F0, atol=1e-12)


def test_quality_and_plausibility_gates_make_a_check_inconclusive(subject_statics):
    vec, axes, up = subject_statics
    o = RecalibrationOptions()
    good = {j: (0.4, 0.15) for j in ("hip_r", "hip_l", "knee_r", "knee_l", "ankle_r", "ankle_l")}
    Q = Rotation.from_rotvec([0.0, 0.0, np.radians(40.0)]).as_matrix()
    v2, a2 = turned(vec, axes, "shank_r", Q)
    bad = dict(good, knee_r=(1.5, 0.5))  # the knee fit does not hold on this window
    cmp = compare_mountings(vec, axes, up, as_identified(v2, a2, up, bad), o, ref_quality=good)
    assert cmp.changed == frozenset() and cmp.inconclusive == frozenset({"thigh_r", "shank_r"})
    cmp = compare_mountings(vec, axes, up, as_identified(v2, a2, up, good), o, ref_quality=good)
    assert cmp.changed == frozenset({"shank_r"}) and cmp.inconclusive == frozenset()
    v3 = dict(vec, **{"pelvis>hip_l": np.array([0.4, 0.0, -0.1])})  # a hip centre 40 cm away
    cmp = compare_mountings(vec, axes, up, as_identified(v3, axes, up, good), o, ref_quality=good)
    assert "pelvis" in cmp.inconclusive and "pelvis" not in cmp.changed


# ------------------------------------------------------------------------------------ slip monitor
def test_hinge_residual_is_orientation_free_and_sees_a_turned_sensor():
    rng = np.random.default_rng(1)
    k = np.array([1.0, 0.0, 0.0])  # hinge axis, nav
    Qp, Qd = Rotation.random(2, random_state=2).as_matrix()  # IMU -> nav of the two segments
    w_p_nav = rng.normal(0.0, 1.0, (200, 3))
    w_d_nav = w_p_nav + rng.normal(0.0, 3.0, (200, 1)) * k  # a hinge: only a rate about k added
    w_p, w_d = w_p_nav @ Qp, w_d_nav @ Qd  # in the IMU frames (Q^T w, row-wise)
    a_p, a_d, s2 = hinge_terms(w_p, w_d, Qp.T @ k, Qd.T @ k)
    assert np.max(np.abs(a_p - a_d)) < 1e-9
    np.testing.assert_allclose(s2, np.sum(w_p ** 2, axis=1) + np.sum(w_d ** 2, axis=1))
    # the distal IMU turned 25 deg about the segment's long axis (nav z, across the hinge axis):
    # its own off-axis rate takes up its flexion rate, the proximal one's is unchanged
    Qd2 = Rotation.from_euler("z", 25.0, degrees=True).as_matrix() @ Qd
    a_p2, a_d2, _ = hinge_terms(w_p, w_d_nav @ Qd2, Qp.T @ k, Qd.T @ k)
    np.testing.assert_allclose(a_p2, a_p)
    rms = lambda x: float(np.sqrt(np.mean(x ** 2)))  # noqa: E731
    assert rms(a_d2) > 1.3 * rms(a_d)
    assert rms(a_p2 - a_d2) > 0.25 * rms(np.linalg.norm(w_d_nav - w_p_nav, axis=1))


def test_suspects_are_the_imus_whose_off_axis_rates_changed():
    """Per joint the change of its proximal and of its distal IMU's off-axis rate (measured at the
    trips of simulated 25 deg slips, rounded); the IMU whose own terms changed most is named."""
    calm = {f"{j}_{s}": 0.0 for j in ("hip", "knee", "ankle") for s in "rl"}
    # thigh_r: its term at the knee (proximal) and at the hip (distal) changed, the shank's did not
    p, d = dict(calm, knee_r=0.06, ankle_r=0.01), dict(calm, hip_r=0.08, ankle_r=-0.05)
    assert suspects_of(p, d, ("knee_r",)) == {"thigh_r"}
    # a fall counts as a change
    assert suspects_of(dict(p, knee_r=-0.06), d, ("knee_r",)) == {"thigh_r"}
    # shank_r: its terms at the knee (distal) and the ankle (proximal)
    p, d = dict(calm, ankle_r=0.14), dict(calm, knee_r=0.26, ankle_r=-0.08)
    assert suspects_of(p, d, ("ankle_r",)) == {"shank_r"}
    assert suspects_of(p, d, ("knee_r", "ankle_r")) == {"shank_r"}
    # foot_r: only its term at the ankle
    p, d = dict(calm, ankle_r=-0.02, knee_r=-0.01), dict(calm, ankle_r=0.06)
    assert suspects_of(p, d, ("ankle_r",)) == {"foot_r"}
    # the pelvis: its terms at both hips
    assert suspects_of(dict(calm, hip_r=0.3, hip_l=0.2), calm, ("hip_r",)) == {"pelvis"}
    # a hip not monitored (no pelvis data): the thigh is judged by its knee alone
    p = dict(calm, knee_r=0.2)
    del p["hip_r"]
    d = dict(calm)
    del d["hip_r"]
    assert suspects_of(p, d, ("knee_r",)) == {"thigh_r"}


def _walk_rates(t: np.ndarray, rng, Q: np.ndarray, noise: float = 0.05) -> np.ndarray:
    """(N, 7, 3) IMU-frame rates of a chain whose knees and ankles are hinges about nav x and whose
    hips add some adduction; IMU -> nav rotations ``Q`` (N, 7, 3, 3)."""
    x, y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    f = 2.0 * math.pi * t[:, None]
    w = np.zeros((len(t), 7, 3))
    w[:, 0] = 0.3 * np.sin(f) * y + 0.2 * np.cos(2 * f) * x
    for s, ph in (("r", 0.0), ("l", math.pi)):
        th, sh, ft = (SEGMENTS.index(f"{seg}_{s}") for seg in ("thigh", "shank", "foot"))
        w[:, th] = w[:, 0] + 2.0 * np.sin(f + ph) * x + 0.4 * np.sin(f + ph + 1.0) * y
        w[:, sh] = w[:, th] + 3.0 * np.sin(f + ph + 0.8) * x
        w[:, ft] = w[:, sh] + 2.5 * np.sin(2 * f + ph) * x
    w += rng.normal(0.0, noise, w.shape)
    return np.einsum("nsji,nsj->nsi", Q, w)  # Q^T w


def _monitor_axes(Q0: np.ndarray) -> dict[str, np.ndarray]:
    from kinestream.estimator.recalibration import HINGE_AXES

    x = np.array([1.0, 0.0, 0.0])
    return {n: Q0[SEGMENTS.index(n.split("@")[1])].T @ x for pair in HINGE_AXES for n in pair}


def _run_monitor(mon: SlipMonitor, t: np.ndarray, w: np.ndarray) -> list:
    present = np.ones(7, bool)
    trips = ((tk, mon.push(tk, wk, present)) for tk, wk in zip(t, w, strict=True))
    return [(tk, trip) for tk, trip in trips if trip is not None]


def test_slip_monitor_trips_on_a_step_of_the_residual_and_names_the_imu():
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 120.0, 0.01)
    Q0 = Rotation.random(7, random_state=5).as_matrix()
    Q = np.broadcast_to(Q0, (len(t), 7, 3, 3)).copy()
    t_slip = 80.0
    th = SEGMENTS.index("thigh_r")
    Q[t >= t_slip, th] = Rotation.from_euler("z", 15.0, degrees=True).as_matrix() @ Q0[th]
    w = _walk_rates(t, rng, Q)
    mon = SlipMonitor(RecalibrationOptions())
    mon.set_axes(_monitor_axes(Q0))
    trips = _run_monitor(mon, t, w)
    assert trips, "no trip"
    t_trip, trip = trips[0]
    assert t_slip < t_trip <= t_slip + 5.0
    assert trip.segments == {"thigh_r"} and "knee_r" in trip.joints
    assert all(trip.short[j] > trip.baseline[j] for j in trip.joints)
    assert mon.trips == len(trips) and mon.last_trip is trips[-1][1]


def test_slip_monitor_ignores_bursts_and_stops():
    """A 2 s stumble (large rates off the hinges) and a 20 s stop are not a slip."""
    rng = np.random.default_rng(6)
    t = np.arange(0.0, 150.0, 0.01)
    Q0 = Rotation.random(7, random_state=7).as_matrix()
    w = _walk_rates(t, rng, np.broadcast_to(Q0, (len(t), 7, 3, 3)))
    burst = (t >= 70.0) & (t < 72.0)
    w[burst] += rng.normal(0.0, 2.0, w[burst].shape)
    stop = (t >= 100.0) & (t < 120.0)
    w[stop] = rng.normal(0.0, 0.05, w[stop].shape)  # standing: sensor noise and sway only
    mon = SlipMonitor(RecalibrationOptions())
    mon.set_axes(_monitor_axes(Q0))
    assert _run_monitor(mon, t, w) == []
    # the same burst lasting longer than half the short window is a step for the monitor
    w2 = _walk_rates(t, rng, np.broadcast_to(Q0, (len(t), 7, 3, 3)))
    long_burst = (t >= 70.0) & (t < 76.0)
    w2[long_burst] += rng.normal(0.0, 2.0, w2[long_burst].shape)
    mon.reset()
    assert _run_monitor(mon, t, w2)


# ------------------------------------------------------------------------------------ on a simulated walk
@pytest.fixture(scope="module")
def slipped_walk_buffers():
    """Two 20 s re-identifications of a treadmill walk whose thigh_r sensor turns 25 deg at 25 s."""
    from kinestream.sim import simulate, to_recording
    from kinestream.sim.simulator import Slip
    from kinestream.sources import ArraySource

    res = simulate("treadmill", 48.0, seed=3, slips=(Slip("thigh_r", 25.0, math.radians(25.0)),))
    o = RecalibrationOptions(buffer_s=20.0)
    buf = StepBuffer(o.buffer_s, o.buffer_rate_hz, res.rate_hz, o.motion_rate_rad_s)
    out = []
    for t, acc, gyr, R, b, missing in grid_steps(ArraySource(to_recording(res))):
        buf.push(t, acc, gyr - b, R, np.array([s in missing for s in SEGMENTS]))
        if (not out and t >= 24.0) or (len(out) == 1 and t >= 47.9):
            assert buf.full and buf.moving_fraction() > 0.6
            out.append(identify(buf))
    return res, o, out


def test_reidentification_detects_the_slipped_thigh_only(slipped_walk_buffers):
    res, o, (before, after) = slipped_walk_buffers
    assert before.cpu_s < 20.0 and after.cpu_s < 20.0
    cmp = compare_mountings(before.vectors, before.axes, before.pelvis_up, after, o,
                            ref_quality=before.quality)
    assert cmp.changed == frozenset({"thigh_r"}), cmp.angle_deg
    assert cmp.angle_deg["thigh_r"] == pytest.approx(25.0, abs=4.0)
    # the identification's own scatter on the unchanged mountings stays well below the threshold
    others = {s: a for s, a in cmp.angle_deg.items() if s != "thigh_r"}
    assert all(a < 0.5 * o.max_angle_deg[segment_kind(s)] for s, a in others.items()), cmp.angle_deg
    assert max(v for s, v in cmp.shift_m.items() if s != "thigh_r") < 0.5 * o.max_shift_m
    # and the re-identified thigh frame is the truth's turned by the slip (within the method's bias)
    vec, axes, up = truth_statics(res)
    F_true = mounting_frame("thigh_r", vec, axes, up)
    turn = Rotation.from_rotvec([0.0, 0.0, math.radians(25.0)]).as_matrix()  # about segment z
    M = res.subject.mounts["thigh_r"].R  # IMU -> segment (before the slip)
    F_slipped = (turn @ M).T @ (M @ F_true)  # the same anatomical directions in the turned IMU frame
    F_new = mounting_frame("thigh_r", after.vectors, after.axes, after.pelvis_up)
    err = math.degrees(Rotation.from_matrix(F_slipped.T @ F_new).magnitude())
    assert err < 8.0


# ------------------------------------------------------------------------------------ end to end (slow)
def _run(source, opts, statics=None):
    from kinestream.estimator.streaming import StreamingEstimator
    from kinestream.listeners import CallbackListener
    from kinestream.pipeline import Pipeline

    recs, health = [], []
    est = StreamingEstimator(opts, statics=statics)
    pl = Pipeline(source, est, [CallbackListener(recs.append, health.append)], health_every_s=0.5)
    pl.run()
    ref = [a for a in recs if a.stage == "refined"]
    t = np.array([a.t_s for a in ref])
    A = np.stack([a.angles_deg for a in ref])
    obs = np.stack([a.observable for a in ref])
    return est, pl, t, A, obs


def _rel_rmse(t, A, t_ref, ref, rng) -> np.ndarray:
    from kinestream.evaluate import angle_errors

    return np.array([e.rel_rmse for e in angle_errors(t, A, t_ref, ref, rng)])


#: Well-observed angles (the sagittal ones and the knee), compared before/after a re-calibration.
SAGITTAL = [ANGLE_COLUMNS.index(c) for c in ANGLE_COLUMNS if c.split("_")[1] in ("flexion", "dorsiflexion")]


@pytest.mark.slow
def test_normal_walk_never_triggers():
    from kinestream.estimator.streaming import StreamingOptions
    from kinestream.sim import simulate, to_recording
    from kinestream.sources import ArraySource

    res = simulate("treadmill", 240.0, seed=7)
    opts = StreamingOptions(recal=RecalibrationOptions(slip_check_s=30.0))
    est, pl, t, A, obs = _run(ArraySource(to_recording(res)), opts)
    h = est.recalibration_health()
    assert h["mounting_checks"] >= 6  # checked every 30 s of movement
    assert h["recalibrations"] == 0 and h["donnings"] == 0 and h["pending"] is None
    assert h["monitor_trips"] == 0 and h["last_trip"] is None
    assert pl.last_health["smoother"]["recalibration"]["recalibrations"] == 0


@pytest.mark.slow
def test_redonning_is_detected_and_recalibrated():
    from kinestream.estimator.streaming import StreamingOptions
    from kinestream.sim import simulate
    from kinestream.sim.donning import remount_recording
    from kinestream.sources import ArraySource

    a = simulate("treadmill", 45.0, seed=3, subject_seed=3)
    b = simulate("treadmill", 100.0, seed=3, subject_seed=3, mounting_seed=11)  # same sensors, re-strapped
    rm = remount_recording(a, b, still_s=30.0)
    opts = StreamingOptions(recal=RecalibrationOptions(doff_min_s=20.0, slip_check_s=0.0))
    est, pl, t, A, obs = _run(ArraySource(rm.recording), opts)
    h = est.recalibration_health()
    assert h["doffings"] == 1 and h["donnings"] == 1 and h["recalibrations"] == 1
    last = h["last"]
    assert last["reason"] == "donning" and set(last["segments"]) == set(SEGMENTS)
    t_on = rm.still[1]
    assert t_on < last["t_s"] < t_on + 100.0
    # between the donning and the re-calibration every joint is flagged not observable
    between = (t > t_on + 5.0) & (t < last["t_s"] - 1.0)
    assert between.any() and not obs[between].any()
    before = _rel_rmse(t, A, rm.t_s, rm.angles_deg, (32.0, 45.0))
    after = _rel_rmse(t, A, rm.t_s, rm.angles_deg, (last["t_s"] + 15.0, rm.t_s[-1]))
    # measured: before 0.5-1.7, after 0.4-2.1 (hips ~1 deg worse while the new statics are provisional)
    assert np.all(after[SAGITTAL] < before[SAGITTAL] + 2.0), (before, after)
    assert np.nanmax(after) < 4.0, after


def _run_slip(segment: str, t_slip: float, angle_deg: float, duration_s: float):
    """A simulated treadmill walk (seed 3) whose ``segment`` IMU slips at ``t_slip``, streamed with
    the default options: (simulation, refined times, angles, observability, recalibration health)."""
    from kinestream.estimator.streaming import StreamingOptions
    from kinestream.sim import simulate, to_recording
    from kinestream.sim.simulator import Slip
    from kinestream.sources import ArraySource

    res = simulate("treadmill", duration_s, seed=3, slips=(Slip(segment, t_slip, math.radians(angle_deg)),))
    est, pl, t, A, obs = _run(ArraySource(to_recording(res)), StreamingOptions())
    return res, t, A, obs, est.recalibration_health()


@pytest.mark.slow
def test_slipped_thigh_sensor_is_recalibrated_alone():
    t_slip = 60.0
    # the hinge-residual monitor trips a few seconds after the slip (the periodic check would come
    # at 150 s), the check on the following 30 s buffer confirms it, applied check_delay_s (15 s) later
    res, t, A, obs, h = _run_slip("thigh_r", t_slip, 25.0, 180.0)
    assert h["recalibrations"] == 1, h
    assert h["monitor_trips"] == 1 and h["last_trip"]["segments"] == ["thigh_r"], h
    t_trip = h["last_trip"]["t_s"]
    assert t_slip < t_trip <= t_slip + 10.0
    last = h["last"]
    assert last["reason"] == "slip" and last["segments"] == ["thigh_r"]
    assert last["angle_deg"]["thigh_r"] == pytest.approx(25.0, abs=5.0)
    assert t_trip < last["t_s"] < t_trip + 60.0
    # from the trip to the re-calibration the thigh's joints are flagged (the refined stream lags
    # the data by the smoother's window, so it is flagged from before the trip)
    right_hip_knee = [i for i, c in enumerate(ANGLE_COLUMNS)
                      if c.endswith("_r") and c.startswith(("hip", "knee"))]
    flagged = (t > t_trip) & (t < last["t_s"] - 6.0)
    assert flagged.any() and not obs[flagged][:, right_hip_knee].any()
    tt, truth = res.truth.t_s, res.truth.angles_deg
    before = _rel_rmse(t, A, tt, truth, (35.0, t_slip))
    after = _rel_rmse(t, A, tt, truth, (last["t_s"] + 15.0, tt[-1]))
    assert np.all(after[right_hip_knee] < before[right_hip_knee] + 1.5), (before, after)
    # the other IMUs kept their statics: the left leg is as accurate as before
    left = [i for i, c in enumerate(ANGLE_COLUMNS) if c.endswith("_l")]
    assert np.all(after[left] < before[left] + 1.0), (before, after)


@pytest.mark.slow
def test_a_slip_below_the_monitor_is_found_by_the_periodic_check():
    # a 10 deg thigh slip does not trip the monitor; the periodic check at 165 s spans it and reads
    # part of the turn (4.6 deg, more than half the thigh's 7 deg), the next buffer confirms it
    t_slip = 150.0
    *_, h = _run_slip("thigh_r", t_slip, 10.0, 260.0)
    assert h["recalibrations"] == 1 and h["monitor_trips"] == 0, h
    last = h["last"]
    assert last["reason"] == "slip" and last["segments"] == ["thigh_r"]
    assert last["angle_deg"]["thigh_r"] == pytest.approx(10.0, abs=2.0)
    assert t_slip < last["t_s"] < t_slip + 90.0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["s01-treadmill", "s01-home"])
def test_shared_recordings_never_trigger(recordings_dir, name):
    from kinestream.estimator.streaming import StreamingOptions
    from kinestream.sources import open_recording

    opts = StreamingOptions(recal=RecalibrationOptions(slip_check_s=30.0))
    est, pl, t, A, obs = _run(open_recording(recordings_dir / name / "recording.kcap"), opts)
    h = est.recalibration_health()
    assert h["mounting_checks"] >= 2
    assert h["recalibrations"] == 0 and h["donnings"] == 0 and h["monitor_trips"] == 0, h
