"""Pipeline wiring: a recording through grid, fusion, smoother and listeners into an angle CSV."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinestream.angles_file import read_angle_csv
from kinestream.conventions import ANGLE_COLUMNS, TABLE_COLUMNS
from kinestream.estimator.streaming import StreamingEstimator
from kinestream.evaluate import angle_errors
from kinestream.listeners import QUALITY_COLUMNS, CallbackListener, CsvListener
from kinestream.pacing import paced, parse_speed
from kinestream.pipeline import Pipeline
from kinestream.records import CalibrationState, ImuSample
from kinestream.sources import open_recording
from kinestream.state_store import StateStore


@pytest.fixture(scope="module")
def replay_run(sim_treadmill, tmp_path_factory):
    """One self-calibrating replay of the simulated recording: (stats, csv path, records, health).

    Without the warm-up's batch refinement: with it the live stream of this 14 s recording would
    start one warm-up length later, leaving too little of it to compare (test_warmup_refinement)."""
    from kinestream.estimator.streaming import StreamingOptions

    out = tmp_path_factory.mktemp("run")
    records, health = [], []
    est = StreamingEstimator(StreamingOptions(selfcal_s=5.0, quality_every_s=3.0, warmup_refine=False))
    csv = CsvListener(out / "angles.csv")
    pipe = Pipeline(open_recording(sim_treadmill / "recording.kcap"), est,
                    [csv, CallbackListener(records.append, health.append)],
                    state_store=StateStore(out / "state"), health_every_s=0.5)
    stats = pipe.run()
    return stats, csv.path, records, health, out


def test_angle_file_has_every_column_and_monotonic_time(replay_run):
    stats, path, records, _, _ = replay_run
    with open(path, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
    assert header == list(TABLE_COLUMNS) + list(QUALITY_COLUMNS)
    t, a = read_angle_csv(path)
    refined = [r for r in records if r.stage == "refined"]
    assert len(t) == len(refined) == stats.refined
    assert np.all(np.diff(t) > 0)
    # the refined stream covers the whole recording at the pelvis rate (200 Hz), warm-up included
    assert t[0] < 0.05 and t[-1] > 13.9
    assert abs(len(t) / (t[-1] - t[0]) - 200.0) < 2.0
    assert np.all(np.isfinite(a))


def test_angles_are_sensible_against_truth(replay_run, sim_treadmill):
    _, path, _, _, _ = replay_run
    t, a = read_angle_csv(path)
    tt, truth = read_angle_csv(sim_treadmill / "truth.csv")
    errs = {e.column: e for e in angle_errors(t, a, tt, truth)}
    # sagittal angles of walking: a working smoother is within a few degrees (relative RMSE);
    # a wiring error (wrong segment, sign or time base) gives tens of degrees
    for col in ("hip_flexion_r", "hip_flexion_l", "knee_flexion_r", "knee_flexion_l",
                "ankle_dorsiflexion_r", "ankle_dorsiflexion_l"):
        assert errs[col].rel_rmse < 4.0, errs[col]
    assert np.nanmax(np.abs(a[:, ANGLE_COLUMNS.index("knee_flexion_r")])) < 90.0


def test_live_and_refined_stages_quality_and_state(replay_run):
    stats, _, records, health, out = replay_run
    live = [r for r in records if r.stage == "live"]
    refined = [r for r in records if r.stage == "refined"]
    assert live and refined
    assert np.all(np.diff([r.t_s for r in live]) > 0)
    # self-calibration path: provisional state reported in every record and in health
    assert {r.calibration for r in refined} == {CalibrationState.PROVISIONAL}
    assert stats.calibration == "provisional"
    assert health and health[-1]["calibration"] == "provisional"
    assert set(health[-1]["stages"]) == {"drivers", "fusion", "smoother", "output"}
    # marginal std: finite and in a plausible range once computed
    std = np.array([r.std_deg for r in refined[-200:]])
    assert np.all(np.isfinite(std)) and np.all(std > 0.0) and np.all(std < 30.0)
    # knee DOFs are always observable (hinge + joint centre), flags are booleans per DOF
    obs = np.array([r.observable for r in refined[-200:]])
    assert obs.shape == (200, 18) and obs[:, ANGLE_COLUMNS.index("knee_flexion_r")].all()
    # live latency measured (in-process replay at max speed)
    assert stats.latency_ms["live_p50"] is not None
    # the simulated knees are hinges: the warm-up's model-fit check passes both
    fit = health[-1]["smoother"]["model_fit"]
    assert fit["unfit"] == [] and set(fit["knee_hinge_ratio"]) == {"knee_r", "knee_l"}
    assert all(r < 0.4 for r in fit["knee_hinge_ratio"].values())
    # state persisted at the end
    doc = StateStore(out / "state").load()
    assert doc is not None and doc["state"] == "provisional" and len(doc["vectors_m"]) == 12


def _flapping(folder, segments):
    """The recording in ``folder`` with each of ``segments`` flapping on a loose strap: its rate gets
    an independent 3-axis component, about 2 rad/s RMS, band-limited to ~3 Hz."""
    from kinestream.sources import load_recording

    rec = load_recording(folder / "recording.kcap")
    rng = np.random.default_rng(5)
    for seg in segments:
        d = rec.segments[seg]
        k = np.exp(-np.arange(0, 0.5, 1.0 / d.rate_hz) / 0.05)  # ~3 Hz first-order smoothing kernel
        flap = np.stack([np.convolve(rng.normal(0.0, 1.0, len(d)), k, "same") for _ in range(3)], axis=1)
        d.gyr_rad_s[:] += flap * (2.0 / flap.std())
    return rec


def test_a_knee_that_is_no_hinge_is_named_and_its_leg_flagged(sim_treadmill):
    """A right shank IMU flapping on a loose strap (its rate gets an independent 3-axis component,
    about 2 rad/s RMS, band-limited to ~3 Hz): that knee does not move like a hinge over the warm-up;
    the estimator names it and publishes the right leg's joints as not observable, the left leg's
    knee as usual. The right leg's IMUs are kept out of the smoother, so the left leg and the right
    hip keep their accuracy (with them in, the left knee flexion spanned ±177°)."""
    from kinestream.estimator.streaming import StreamingOptions
    from kinestream.sources import ArraySource

    rec = _flapping(sim_treadmill, ("shank_r",))
    records = []
    est = StreamingEstimator(StreamingOptions(selfcal_s=5.0, quality_every_s=3.0))
    Pipeline(ArraySource(rec), est, [CallbackListener(records.append)]).run()
    assert est.model_fit["unfit"] == ["knee_r"]
    assert est.model_fit["knee_hinge_ratio"]["knee_r"] > 0.4 > est.model_fit["knee_hinge_ratio"]["knee_l"]
    obs = np.array([r.observable for r in records if r.stage == "refined"])
    right = [i for i, c in enumerate(ANGLE_COLUMNS) if c.endswith("_r")]
    assert len(obs) > 100 and not obs[:, right].any()
    assert obs[-200:, ANGLE_COLUMNS.index("knee_flexion_l")].all()  # once its quality is computed
    ref = [r for r in records if r.stage == "refined"]
    tt, truth = read_angle_csv(sim_treadmill / "truth.csv")
    errs = {e.column: e.rel_rmse for e in angle_errors(np.array([r.t_s for r in ref]),
                                                         np.array([r.angles_deg for r in ref]), tt, truth)}
    # measured: 0.6 (knee) and 1.6 (hip) deg without the flapping shank, 6.1 and 2.0 with it
    assert errs["knee_flexion_l"] < 10.0 and errs["hip_flexion_l"] < 4.0
    assert errs["hip_flexion_r"] < 4.0  # fused thigh and pelvis orientations (measured 2.8 deg)


def test_a_pelvis_only_smoother_streams_without_failures(sim_treadmill):
    """Both shanks flapping: both knees fail the hinge test and the smoother holds the pelvis alone.
    Its keyframes must leave the window without a numerical failure: with angular-velocity variables
    tied to the static gyro bias alone, iSAM2 merged one into the bias's clique and the fixed-lag
    smoother could not marginalise it (default 4 s lag: one failure and re-anchor in this 14 s
    recording, ten in the 100 s qmt full-body one)."""
    from kinestream.sources import ArraySource

    est = StreamingEstimator()
    rec = _flapping(sim_treadmill, ("shank_r", "shank_l"))
    Pipeline(ArraySource(rec), est, []).run()
    assert est.model_fit["unfit"] == ["knee_r", "knee_l"]
    assert est.opts.lag_s == 4.0 and est.updates >= 65  # 5 keyframes/s over 14 s
    assert est.failures == 0 and est.restarts == 0


def test_warmup_refinement(sim_treadmill, replay_run):
    """The warm-up refined by the batch LM (on a background thread; streaming starts one warm-up
    length after the buffer): the refined stream still covers the recording from its first step,
    live angles start after that wait, and the hips are closer to the truth than from the algebraic
    identification alone (the replay_run fixture, same recording and options otherwise). The stream
    starts from the refinement's biases and holds its axes as a calibration's: with the loose
    self-calibration priors on them the hips were 0.62/0.87/0.59/0.85."""
    from kinestream.estimator.streaming import StreamingOptions

    records = []
    est = StreamingEstimator(StreamingOptions(selfcal_s=5.0, quality_every_s=3.0))
    Pipeline(open_recording(sim_treadmill / "recording.kcap"), est, [CallbackListener(records.append)]).run()
    ref = [r for r in records if r.stage == "refined"]
    live = [r for r in records if r.stage == "live"]
    t = np.array([r.t_s for r in ref])
    assert t[0] < 0.01 and np.all(np.diff(t) > 0) and abs(len(t) / (t[-1] - t[0]) - 200.0) < 3.0
    assert live and live[0].t_s >= 2 * est.warmup_data_s - 0.05
    tt, truth = read_angle_csv(sim_treadmill / "truth.csv")

    def hip_errors(recs):
        rs = [r for r in recs if r.stage == "refined"]
        errs = {e.column: e.rel_rmse for e in angle_errors(np.array([r.t_s for r in rs]),
                                                             np.array([r.angles_deg for r in rs]), tt, truth)}
        return np.array([errs[c] for c in ("hip_flexion_r", "hip_adduction_r", "hip_flexion_l",
                                           "hip_adduction_l")])

    # measured: 0.38/0.70/0.38/0.62 deg refined, 1.21/1.83/0.69/0.88 from the algebraic identification
    refined, algebraic = hip_errors(records), hip_errors(replay_run[2])
    assert np.all(refined < 0.85) and refined.mean() < 0.6, (refined, algebraic)


def test_refined_matches_live_closely_on_the_same_steps(replay_run):
    _, _, records, _, _ = replay_run
    live = {round(r.t_s, 4): r.angles_deg for r in records if r.stage == "live" and r.t_s > 6.0}
    ref = {round(r.t_s, 4): r.angles_deg for r in records if r.stage == "refined" and r.t_s > 6.0}
    common = sorted(set(live) & set(ref))
    assert len(common) > 500
    d = np.array([live[t] - ref[t] for t in common])
    knee = ANGLE_COLUMNS.index("knee_flexion_r")
    # the two stages come from the same smoother: they differ by the window's refinement only
    assert np.sqrt(np.mean(d[:, knee] ** 2)) < 3.0


def _sample(t: float) -> ImuSample:
    return ImuSample("pelvis", t, t, np.zeros(3), np.zeros(3), 0)


def test_pacing_releases_at_real_time():
    now = [0.0]
    slept = []

    def clock():
        return now[0]

    def sleep(dt):
        slept.append(dt)
        now[0] += dt

    out = list(paced((_sample(t) for t in (10.0, 10.5, 11.0, math.nan, 12.0)), 2.0, clock, sleep))
    assert len(out) == 5
    assert slept == pytest.approx([0.25, 0.25, 0.5])
    assert list(paced((_sample(t) for t in (0.0, 5.0)), None, clock, sleep))[1].t_s == 5.0
    assert len(slept) == 3


def test_parse_speed():
    assert parse_speed("max") is None
    assert parse_speed("1.0") == 1.0
    for bad in ("fast", "0", "-1", "nan"):
        with pytest.raises(ValueError):
            parse_speed(bad)
