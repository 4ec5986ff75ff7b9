"""Whole-pipeline faults: the pipeline stays up, the fault shows in health, unaffected joints keep
flowing, affected joints are NaN while the sensor is out and recover after it returns.

One simulated treadmill walk (26 s) with, at once:

* foot_l out for 3 s (its capture records between 14 and 17 s removed: cut mid-message, as when a
  cable is pulled), which affects the left ankle only;
* shank_r sending 0.1 s of NaN samples at 8 s (flagged INVALID by the decoder, skipped by the grid,
  bridged by interpolation: no output disturbance).
* on every port, the simulator's wire faults: garbage bursts (1 per s) and bit flips (2e-5 per byte),
  counted per sensor in health.

Also: one IMU absent from the start (self-calibration, and with known statics). These tests run the
full estimator (about 20 s); the hardware-in-the-loop run over ptys runs in real time: ``--runslow``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from faultgen import cut_port

from kinestream.angles_file import read_angle_csv
from kinestream.conventions import ANGLE_COLUMNS
from kinestream.estimator.streaming import StreamingEstimator, StreamingOptions
from kinestream.listeners import CallbackListener
from kinestream.pipeline import Pipeline
from kinestream.records import SampleFlag
from kinestream.sources import open_recording

OUT = (14.0, 17.0)
NAN_SPAN = (8.0, 8.1)
LEFT_ANKLE = [i for i, c in enumerate(ANGLE_COLUMNS) if c.startswith("ankle_") and c.endswith("_l")]
UNAFFECTED = [i for i in range(18) if i not in LEFT_ANKLE]
#: the joints of thigh_l (left hip and knee)
LEFT_HIP_KNEE = [i for i, c in enumerate(ANGLE_COLUMNS)
                 if c.endswith("_l") and c.startswith(("hip_", "knee_"))]
#: Well-observed sagittal angles of the joints that do not depend on foot_l.
SAGITTAL = [ANGLE_COLUMNS.index(c) for c in ("hip_flexion_r", "hip_flexion_l", "knee_flexion_r",
                                               "knee_flexion_l", "ankle_dorsiflexion_r")]


class _NanInjector:
    """Source wrapper: shank_r samples in NAN_SPAN get NaN specific force and the INVALID flag, as the
    Xbus decoder delivers a NaN sample (see test_driver_faults)."""

    def __init__(self, src) -> None:
        self.src = src
        self.injected = 0

    def __iter__(self):
        for s in self.src:
            if s.segment == "shank_r" and NAN_SPAN[0] <= s.t_s < NAN_SPAN[1]:
                self.injected += 1
                s = dataclasses.replace(s, acc_m_s2=np.full(3, np.nan), flags=s.flags | SampleFlag.INVALID)
            yield s

    @property
    def stats(self):
        return self.src.stats

    def close(self) -> None:
        self.src.close()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from kinestream.sim import simulate, write_recording

    tmp = tmp_path_factory.mktemp("pipefaults")
    rec = write_recording(simulate("treadmill", 26.0, seed=3), tmp / "sim", faults="garbage=1,bitflips=2e-5")
    faulty = cut_port(rec / "recording.kcap", tmp / "faulty.kcap", "foot_l", *OUT)
    records, health = [], []
    newest = [float("nan")]  # output time of the newest live record: "now" for a health snapshot

    def on_angles(a):
        records.append(a)
        if a.stage == "live":
            newest[0] = a.t_s

    src = _NanInjector(open_recording(faulty))
    opts = StreamingOptions(selfcal_s=5.0, init_s=3.0, quality_every_s=3.0)
    listener = CallbackListener(on_angles, lambda doc: health.append((newest[0], doc)))
    pipe = Pipeline(src, StreamingEstimator(opts), [listener], health_every_s=0.05)
    stats = pipe.run()
    t_true, truth = read_angle_csv(rec / "truth.csv")
    refined = [r for r in records if r.stage == "refined"]
    t = np.array([r.t_s for r in refined])
    a = np.array([r.angles_deg for r in refined])
    ref = np.column_stack([np.interp(t, t_true, truth[:, j]) for j in range(18)])
    return {"stats": stats, "health": health, "records": records, "t": t, "a": a, "truth": ref,
            "injected": src.injected}


def _shape_err(run, lo: float, hi: float, cols) -> np.ndarray:
    """Per column: mean |error| with the offset removed per second (the shape of the curve, robust
    to the slow drift of weakly observable DOFs), over [lo, hi), degrees."""
    t, a, ref = run["t"], run["a"], run["truth"]
    errs = []
    for w in np.arange(lo, hi - 0.5, 1.0):
        m = (t >= w) & (t < min(w + 1.0, hi))
        e = a[m][:, cols] - ref[m][:, cols]
        errs.append(np.nanmean(np.abs(e - np.nanmean(e, axis=0)), axis=0))
    return np.nanmean(np.array(errs), axis=0)


def test_pipeline_stays_up_through_the_faults(run):
    st = run["stats"]
    assert st.data_s > 25.5 and not st.stopped
    t = run["t"]
    assert t[-1] > 25.5 and abs(len(t) / (t[-1] - t[0]) - 200.0) < 3.0  # refined at the pelvis rate
    assert np.all(np.diff(t) > 0)


def test_invalid_samples_are_counted_and_bridged(run):
    assert run["injected"] == 20
    assert run["health"][-1][1]["dropped"]["samples"] >= 20
    m = (run["t"] >= NAN_SPAN[0] - 0.5) & (run["t"] < NAN_SPAN[1] + 0.5)
    assert np.all(np.isfinite(run["a"][m]))  # 0.1 s of bad samples: interpolated, not NaN
    before = _shape_err(run, 6.0, NAN_SPAN[0], SAGITTAL)
    during = _shape_err(run, NAN_SPAN[0], NAN_SPAN[0] + 1.0, SAGITTAL)
    assert np.all(during < before + 1.0), (before, during)


def test_unaffected_joints_keep_flowing_while_a_sensor_is_out(run):
    t, a = run["t"], run["a"]
    m = (t >= OUT[0]) & (t < OUT[1])
    assert np.all(np.isfinite(a[m][:, UNAFFECTED]))
    before = _shape_err(run, 10.0, OUT[0], SAGITTAL)
    during = _shape_err(run, OUT[0], OUT[1], SAGITTAL)
    names = [ANGLE_COLUMNS[i] for i in SAGITTAL]
    assert np.all(during < before + 2.0), dict(zip(names, during, strict=True))


def test_affected_joints_are_nan_while_the_sensor_is_out(run):
    t, a = run["t"], run["a"]
    # The grid waits max_wait_s (0.25 s) before it calls a sensor silent; the cut is in host time,
    # which runs a few ms off the output time: keep 0.1 s off the end.
    m = (t >= OUT[0] + 0.3) & (t < OUT[1] - 0.1)
    assert m.sum() > 500
    assert np.all(np.isnan(a[m][:, LEFT_ANKLE]))
    live = [r for r in run["records"] if r.stage == "live" and OUT[0] + 0.3 <= r.t_s < OUT[1] - 0.1]
    assert live and all(np.all(np.isnan(r.angles_deg[LEFT_ANKLE])) for r in live)


def test_sensor_outage_is_reported_in_health(run):
    during = [doc for t, doc in run["health"] if OUT[0] + 0.5 <= t < OUT[1] - 0.3]
    assert len(during) >= 3, "no health snapshots during the outage"
    for h in during:
        foot = h["sensors"]["foot_l"]
        assert foot["connected"] is False and foot["message"].startswith("foot_l: no samples for ")
        assert all(h["sensors"][s]["connected"] for s in h["sensors"] if s != "foot_l")
    before = [doc for t, doc in run["health"] if 8.0 <= t < OUT[0]]
    assert before and all(h["sensors"]["foot_l"]["connected"] for h in before)
    after = run["health"][-1][1]["sensors"]["foot_l"]
    assert after["connected"] is True and "message" not in after
    assert after["errors"] > 0  # the cut left lost samples and broken messages
    # wire faults on every port: counted per sensor, and the pipeline took them in its stride
    assert all(d["errors"] > 0 for d in run["health"][-1][1]["sensors"].values())


def test_affected_joints_recover_within_three_seconds(run):
    t, a = run["t"], run["a"]
    assert np.all(np.isfinite(a[t >= OUT[1] + 0.5][:, LEFT_ANKLE]))  # NaN only while out
    before = _shape_err(run, 9.0, OUT[0], LEFT_ANKLE)
    after = _shape_err(run, OUT[1] + 3.0, OUT[1] + 6.0, LEFT_ANKLE)
    assert np.all(after < before + 1.0), (before, after)  # back to the accuracy before the outage


@pytest.mark.slow
def test_kinestream_run_on_live_ports_with_an_unplugged_imu(tmp_path):
    """Hardware in the loop: ``kinestream run box.toml`` reads seven replayed ptys (Xbus conversation
    on every open); foot_l is unplugged for 3 s. The run stays up, says so on stderr, the left ankle
    is NaN while foot_l is out and every other angle keeps flowing."""
    import signal
    import subprocess
    import sys
    import time

    from ptyrig import box_for

    from kinestream.replay import Replayer, Unplug
    from kinestream.sim import simulate, write_recording

    rec = write_recording(simulate("treadmill", 24.0, seed=6), tmp_path / "sim")
    csv = tmp_path / "angles.csv"
    with Replayer(rec / "recording.kcap", tmp_path / "pty", speed=1.0,
                  unplug=[Unplug("foot_l", at_s=12.0, duration_s=3.0)]) as rp:
        cfg = tmp_path / "box.toml"
        lines = ['box_id = "hil"']
        for p in box_for(rp).ports:
            lines += ["[[ports]]", f'path = "{p.path}"', 'protocol = "xbus"', f'segment = "{p.segment}"']
        cfg.write_text("\n".join(lines) + "\n")
        proc = subprocess.Popen([sys.executable, "-m", "kinestream", "run", str(cfg), "--no-zenoh", "-o",
                                 str(csv), "--selfcal-s", "5", "--state-dir", str(tmp_path / "state")],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline and not all(s.state == "done" for s in rp.status()):
                assert proc.poll() is None, proc.stderr.read()[-3000:]
                time.sleep(0.1)
            # On a loaded machine the run may lag the ports: let it catch up before stopping it.
            catch_up = time.monotonic() + 60
            while time.monotonic() < catch_up and proc.poll() is None:
                if csv.exists() and csv.stat().st_size > 8192:
                    with open(csv, "rb") as f:
                        f.seek(-4096, 2)
                        rows = f.read().splitlines()
                    if float(rows[-2].split(b",", 1)[0]) > 19.0:
                        break
                time.sleep(0.5)
            proc.send_signal(signal.SIGTERM)
            err = proc.communicate(timeout=120)[1]
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0 and "Traceback" not in err, err[-3000:]
    assert "foot_l" in err and "disconnected" in err and "no samples since" in err
    t, a = read_angle_csv(csv)
    assert t[-1] > 18.0 and np.all(np.diff(t) > 0)
    # The unplug is timed from foot_l's stream start (wall time); keep half a second off each end.
    out = (t >= 12.5) & (t < 14.5)
    assert out.sum() > 100  # 400 steps; fewer when a lagging run overflowed the reader's queue
    assert np.all(np.isnan(a[out][:, LEFT_ANKLE]))
    # On a loaded machine a replayed port can stall for more than the grid's 0.25 s wait; its joints
    # are then NaN for that moment too (correct: never stale), so "keeps flowing" is 90 % here.
    assert np.isfinite(a[out][:, UNAFFECTED]).mean() > 0.9
    # Back (reopened, configured) about 0.6 s after 15 s: the left ankle flows again, at least one
    # whole second without a gap (a run that lags the ports on a loaded machine overflows the
    # reader's queue now and then, which gives short NaN spans for every joint: never stale values).
    back = (t >= 15.8) & (t < t[-1] - 1.0)
    ok = np.isfinite(a[back][:, LEFT_ANKLE]).all(axis=1)
    longest = max((len(r) for r in "".join("1" if v else "0" for v in ok).split("0")), default=0)
    assert longest >= 200, longest


@pytest.fixture(scope="module")
def no_foot(tmp_path_factory):
    """The same walk with foot_l absent from the start (its port never delivers anything)."""
    from kinestream.sim import simulate, write_recording

    tmp = tmp_path_factory.mktemp("nofoot")
    rec = write_recording(simulate("treadmill", 12.0, seed=3), tmp / "sim")
    faulty = cut_port(rec / "recording.kcap", tmp / "nofoot.kcap", "foot_l", -1.0, 1e9)
    records, health = [], []
    opts = StreamingOptions(selfcal_s=5.0, init_s=3.0, quality_every_s=3.0)
    pipe = Pipeline(open_recording(faulty), StreamingEstimator(opts),
                    [CallbackListener(records.append, health.append)], health_every_s=0.05)
    return pipe.run(), records, health


def test_imu_missing_from_the_start_is_reported_in_health(no_foot):
    stats, _, health = no_foot
    assert stats.samples > 6 * 12 * 200 * 0.95  # the six others were all read
    foot = health[-1]["sensors"]["foot_l"]
    assert foot["connected"] is False and foot["message"].startswith("foot_l: no samples for ")


def test_imu_missing_from_the_start_leaves_the_other_joints_flowing(no_foot):
    _, records, _ = no_foot
    refined = [r for r in records if r.stage == "refined"]
    assert len(refined) > 1000
    a = np.array([r.angles_deg for r in refined])
    assert np.all(np.isnan(a[:, LEFT_ANKLE])) and np.all(np.isfinite(a[:, UNAFFECTED]))
    # self-calibrated without foot_l, the left tibia's long axis rests on a placeholder ankle centre:
    # the left knee flows but is flagged; the other joints keep their observability flags
    knee_l = [ANGLE_COLUMNS.index(c) for c in ANGLE_COLUMNS if c.startswith("knee_") and c.endswith("_l")]
    obs = np.array([r.observable for r in refined])
    assert not obs[:, knee_l].any() and obs[-1, ANGLE_COLUMNS.index("knee_flexion_r")]


def _sagittal_shape_rmse(records, truth_csv, cols, t_from: float, t_to: float = np.inf) -> np.ndarray:
    """Per column: RMSE with the mean offset removed of the refined angles in [t_from, t_to), deg."""
    t_true, truth = read_angle_csv(truth_csv)
    refined = [r for r in records if r.stage == "refined" and t_from <= r.t_s < t_to]
    t = np.array([r.t_s for r in refined])
    e = np.array([r.angles_deg[cols] for r in refined]) - np.column_stack(
        [np.interp(t, t_true, truth[:, c]) for c in cols])
    return np.sqrt(np.mean((e - e.mean(axis=0)) ** 2, axis=0))


@pytest.fixture(scope="module")
def no_thigh_l(tmp_path_factory):
    """A simulated walk, the statics a self-calibration found on it, and the walk with thigh_l
    absent from the start: (folder, its statics, its foot frames, the cut recording)."""
    from kinestream.sim import simulate, write_recording

    tmp = tmp_path_factory.mktemp("nothigh")
    rec = write_recording(simulate("treadmill", 24.0, seed=4), tmp / "sim")
    first = StreamingEstimator(StreamingOptions(selfcal_s=8.0, init_s=3.0))
    Pipeline(open_recording(rec / "recording.kcap"), first, []).run()
    cut = cut_port(rec / "recording.kcap", tmp / "cut.kcap", "thigh_l", -1.0, 1e9)
    return rec, first.statics, first.foot_frames, cut


def _run_known(src, statics, foot_M, opts: StreamingOptions):
    """Stream ``src`` with a copy of known statics: (records, estimator)."""
    import copy

    records = []
    est = StreamingEstimator(opts, statics=copy.deepcopy(statics), foot_M=foot_M)
    Pipeline(open_recording(src), est, [CallbackListener(records.append)]).run()
    return records, est


def test_known_statics_keep_a_leg_without_its_thigh_imu_flowing(no_thigh_l):
    """With vectors and axes known (calibration file or persisted state), thigh_l absent from the
    start takes only the left hip and knee: the left shank and foot float (no joint to the pelvis)
    and the left ankle angles flow as accurately as with all seven IMUs."""
    rec, statics, foot_M, cut = no_thigh_l
    runs = {name: _run_known(src, statics, foot_M, StreamingOptions(init_s=3.0))
            for name, src in (("all", rec / "recording.kcap"), ("no_thigh_l", cut))}
    records, est = runs["no_thigh_l"]
    refined = np.array([r.angles_deg for r in records if r.stage == "refined"])
    assert len(refined) > 3000 and np.all(np.isnan(refined[:, LEFT_HIP_KNEE]))
    kept = [i for i in range(18) if i not in LEFT_HIP_KNEE]
    assert np.all(np.isfinite(refined[:, kept]))
    assert est.failures == 0
    ankle_l = [ANGLE_COLUMNS.index("ankle_dorsiflexion_l"), ANGLE_COLUMNS.index("ankle_inversion_l")]
    with_all = _sagittal_shape_rmse(runs["all"][0], rec / "truth.csv", ankle_l, 5.0)
    without = _sagittal_shape_rmse(records, rec / "truth.csv", ankle_l, 5.0)
    assert np.all(without < with_all + 0.3) and np.all(without < 1.5), (with_all, without)


def test_known_statics_without_a_refinement_stream_from_the_short_alignment(no_thigh_l, caplog):
    """An IMU absent with known statics: no batch refinement of the (15 s) warm-up, so the headings
    come from the algebraic alignment of its last ``init_unrefined_s`` only (a longer one follows
    the fused headings' drift less well), and the angles start there, with a warning."""
    import logging

    rec, statics, foot_M, cut = no_thigh_l
    opts = StreamingOptions()
    with caplog.at_level(logging.WARNING, logger="kinestream.estimator.streaming"):
        records, est = _run_known(cut, statics, foot_M, opts)
    refined = [r for r in records if r.stage == "refined"]
    t0 = opts.init_s - opts.init_unrefined_s
    assert abs(refined[0].t_s - t0) < 0.1, refined[0].t_s
    assert "warm-up not refined: streaming from its last 5.0 s" in caplog.text
    kept = [i for i in range(18) if i not in LEFT_HIP_KNEE]
    a = np.array([r.angles_deg for r in refined])
    assert np.all(np.isfinite(a[:, kept])) and est.failures == 0
    right = [ANGLE_COLUMNS.index(c) for c in ("hip_flexion_r", "knee_flexion_r")]
    assert np.all(_sagittal_shape_rmse(records, rec / "truth.csv", right, t0 + 1.0) < 2.0)


def test_a_silent_pelvis_takes_only_the_hips(tmp_path):
    """The pelvis IMU (the grid's clock) out for 3 s: the grid runs on another IMU's samples, the
    hips are NaN while it is out, knees and ankles keep flowing, and the hips come back."""
    from kinestream.sim import simulate, write_recording

    rec = write_recording(simulate("treadmill", 22.0, seed=3), tmp_path / "sim")
    out_s = (12.0, 15.0)
    cut = cut_port(rec / "recording.kcap", tmp_path / "cut.kcap", "pelvis", *out_s)
    records = []
    pipe = Pipeline(open_recording(cut), StreamingEstimator(StreamingOptions(selfcal_s=5.0, init_s=3.0)),
                    [CallbackListener(records.append)])
    pipe.run()
    refined = [r for r in records if r.stage == "refined"]
    t = np.array([r.t_s for r in refined])
    a = np.array([r.angles_deg for r in refined])
    assert np.all(np.diff(t) > 0) and abs(len(t) / (t[-1] - t[0]) - 200.0) < 3.0  # no step lost
    hips = [i for i, c in enumerate(ANGLE_COLUMNS) if c.startswith("hip_")]
    rest = [i for i in range(18) if i not in hips]
    during = (t >= out_s[0] + 0.3) & (t < out_s[1] - 0.1)
    assert during.sum() > 400 and np.all(np.isnan(a[during][:, hips]))
    assert np.all(np.isfinite(a[:, rest]))
    assert np.all(np.isfinite(a[t >= out_s[1] + 0.5][:, hips]))
    cols = [ANGLE_COLUMNS.index(c) for c in ("knee_flexion_r", "knee_flexion_l", "ankle_dorsiflexion_r")]
    before = _sagittal_shape_rmse(records, rec / "truth.csv", cols, 7.0, out_s[0] - 0.2)
    while_out = _sagittal_shape_rmse(records, rec / "truth.csv", cols, out_s[0] - 0.2, out_s[1] + 0.5)
    assert np.all(while_out < before + 1.0), (before, while_out)
    hip_flex = [ANGLE_COLUMNS.index(c) for c in ("hip_flexion_r", "hip_flexion_l")]
    before = _sagittal_shape_rmse(records, rec / "truth.csv", hip_flex, 7.0, out_s[0] - 0.2)
    after = _sagittal_shape_rmse(records, rec / "truth.csv", hip_flex, out_s[1] + 3.0, 22.0)
    assert np.all(after < before + 1.0), (before, after)
