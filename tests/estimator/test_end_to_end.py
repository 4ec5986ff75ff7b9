"""End-to-end: a short simulated treadmill walk (random subject and mounting), self-calibrated solve,
angles compared with the simulator's truth; calibration file round trip."""

from __future__ import annotations

import numpy as np
import pytest

from kinestream.conventions import ANGLE_COLUMNS, SEGMENTS
from kinestream.estimator import calibration, solve
from kinestream.evaluate import angle_errors


@pytest.fixture(scope="module")
def short_walk():
    from kinestream.sim import simulate
    from kinestream.sim.recording import to_recording

    sim = simulate("treadmill", 20.0, seed=3)
    t, acc, gyr = solve.common_grid(to_recording(sim))
    return sim, t, acc, gyr


def _rel(errs, column_prefix):
    vals = [e.rel_rmse for e in errs if e.column.startswith(column_prefix)]
    return float(np.mean(vals))


def test_self_calibrated_solve_on_simulated_walk(short_walk):
    sim, t, acc, gyr = short_walk
    opts = solve.SolveOptions(window_s=20.0, max_restarts=1)
    res = solve.solve_recording_arrays(t, acc, gyr, None, opts)
    assert res.angles_deg.shape == (len(t), len(ANGLE_COLUMNS))
    assert np.isfinite(res.angles_deg).all()
    errs = angle_errors(res.t_s, res.angles_deg, sim.truth.t_s, sim.truth.angles_deg, (1.0, 19.0))
    # walking, no calibration task, random mounting: knee and ankle are well observed
    assert _rel(errs, "knee_flexion") < 2.0
    assert _rel(errs, "ankle_dorsiflexion") < 2.0
    assert _rel(errs, "hip_flexion") < 3.0
    knee_abs = np.mean([e.abs_rmse for e in errs if e.column.startswith("knee_flexion")])
    assert knee_abs < 5.0
    # knee flexion sign: the estimate follows the truth, it is not mirrored
    i = ANGLE_COLUMNS.index("knee_flexion_r")
    est = np.interp(sim.truth.t_s, res.t_s, res.angles_deg[:, i])
    assert np.corrcoef(est, sim.truth.angles_deg[:, i])[0, 1] > 0.95
    w = res.windows[0]
    assert w.error_final < w.error_initial
    # the hip hinge is written in the pelvis frame only: the per-thigh hip axes are not estimated,
    # but the statics keep their identified values for the slip monitor
    for s in ("r", "l"):
        k = w.statics.axes[f"hip_{s}@thigh_{s}"]
        assert np.linalg.norm(k) == pytest.approx(1.0)
        assert k @ w.statics.axes[f"knee_{s}@thigh_{s}"] > 0.5  # both point right, near the knee axis


def test_solve_without_the_hip_hinge(short_walk):
    """ModelOptions.hip_hinge off with a calibration whose hip centres were not located (its
    ``pelvis_right`` set): there is no hip axis, so the pelvis right direction comes from the knee
    axes; the hips are still measured."""
    from dataclasses import replace

    sim, t, acc, gyr = short_walk
    opts = solve.SolveOptions(window_s=10.0, max_restarts=0)
    opts = replace(opts, model=replace(opts.model, hip_hinge=False))
    n = int(10.0 / np.median(np.diff(t)))
    t, acc, gyr = t[:n], {s: a[:n] for s, a in acc.items()}, {s: g[:n] for s, g in gyr.items()}
    known = solve.solve_recording_arrays(t, acc, gyr, None, opts).windows[0].statics
    known.pelvis_right = np.array([1.0, 0.0, 0.0])  # only "not located" matters, not the value
    res = solve.solve_recording_arrays(t, acc, gyr, calibration.Calibration(known, {}, {}, ""), opts)
    st = res.windows[0].statics
    assert "hip@pelvis" not in st.axes
    # the right direction is horizontal in the pelvis frame and along the knee axes (pointing right)
    assert abs(st.pelvis_right @ st.pelvis_up) < 1e-9
    assert st.pelvis_right @ st.frames()["pelvis"][:, 0] == pytest.approx(1.0)
    assert np.isfinite(res.angles_deg).all()
    errs = angle_errors(res.t_s, res.angles_deg, sim.truth.t_s, sim.truth.angles_deg, (1.0, 9.0))
    assert _rel(errs, "hip_flexion") < 3.0
    assert _rel(errs, "knee_flexion") < 2.0


def test_calibration_file_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    from kinestream.estimator import keys as K

    st = solve.Statics({n: rng.normal(size=3) * 0.2 for n in K.VECTORS},
                       {n: (lambda v: v / np.linalg.norm(v))(rng.normal(size=3)) for n in K.AXES},
                       np.array([0.0, 0.6, 0.8]),
                       {s: rng.normal(size=3) * 1e-3 for s in SEGMENTS},
                       {s: rng.normal(size=3) * 0.05 for s in SEGMENTS})
    exc = {f"{j}_{s}": {"ratio": 0.5, "moved": True, "well_excited": True}
           for j in ("hip", "knee", "ankle") for s in ("r", "l")}
    cal = calibration.Calibration(st, {"converged": True, "error_final": 12.5}, exc, "x.kcap")
    path = calibration.save_calibration(tmp_path / "calib.json", cal)
    back = calibration.load_calibration(path)
    for n in K.VECTORS:
        np.testing.assert_allclose(back.statics.vectors[n], st.vectors[n], rtol=1e-12)
    for n in K.AXES:
        np.testing.assert_allclose(back.statics.axes[n], st.axes[n], rtol=1e-12)
    np.testing.assert_allclose(back.statics.pelvis_up, st.pelvis_up, rtol=1e-12)
    for s in SEGMENTS:
        np.testing.assert_allclose(back.statics.gyr_bias[s], st.gyr_bias[s], rtol=1e-12)
    assert back.fit["error_final"] == 12.5
    assert back.hips_excited
    assert all(back.well_excited().values())


def test_calibration_file_errors(tmp_path):
    from kinestream.errors import CalibrationError

    with pytest.raises(CalibrationError, match="does not exist"):
        calibration.load_calibration(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationError, match="not readable JSON"):
        calibration.load_calibration(bad)
    bad.write_text('{"format": "other/1"}')
    with pytest.raises(CalibrationError, match="expected 'kinestream-calibration/1'"):
        calibration.load_calibration(bad)
    bad.write_text('{"format": "kinestream-calibration/1", "vectors_m": {}}')
    with pytest.raises(CalibrationError, match="vectors_m"):
        calibration.load_calibration(bad)


def test_joint_excitation_tells_hinge_from_multi_dof_motion():
    from scipy.spatial.transform import Rotation

    t = np.arange(0, 10, 0.01)
    R = {s: np.repeat(np.eye(3)[None], len(t), axis=0) for s in SEGMENTS}
    gyr = {s: np.zeros((len(t), 3)) for s in SEGMENTS}
    # right hip: 1-DOF swing about x; left hip: swing about x plus abduction about y
    rate_r = np.column_stack([np.cos(t), 0 * t, 0 * t])
    rate_l = np.column_stack([np.cos(t), 0.8 * np.sin(1.7 * t), 0 * t])
    for side, rate in (("r", rate_r), ("l", rate_l)):
        rv = np.cumsum(rate * 0.01, axis=0)
        for seg in (f"thigh_{side}", f"shank_{side}", f"foot_{side}"):  # rigid leg: knee, ankle still
            gyr[seg] = rate
            R[seg] = Rotation.from_rotvec(rv).as_matrix()
    exc = calibration.joint_excitation(R, gyr)
    assert exc["hip_r"]["ratio"] < 0.05 and not exc["hip_r"]["well_excited"]
    assert exc["hip_l"]["ratio"] > 0.5 and exc["hip_l"]["well_excited"]
    assert exc["hip_r"]["moved"] and not exc["knee_r"]["moved"]


def test_self_calibrated_home_walk_keeps_one_pelvis_frame():
    """Self-calibrated from a home walk (turns, starts, stops): walking does not locate the hip
    centres, so their line must not define the pelvis frame window by window (it moved 10° between
    two windows of this walk and hip rotation read 4.9/5.1° relative RMSE); the shared hip axis does."""
    from kinestream.sim import simulate
    from kinestream.sim.recording import to_recording

    sim = simulate("home", 40.0, seed=5)
    t, acc, gyr = solve.common_grid(to_recording(sim))
    res = solve.solve_recording_arrays(t, acc, gyr, None, solve.SolveOptions(window_s=20.0, max_restarts=1))
    assert all(w.statics.pelvis_right is not None for w in res.windows)
    x0, x1 = (solve.window_frames(w)["pelvis"][:, 0] for w in res.windows)
    assert np.degrees(np.arccos(np.clip(x0 @ x1, -1.0, 1.0))) < 3.0
    errs = angle_errors(res.t_s, res.angles_deg, sim.truth.t_s, sim.truth.angles_deg, (1.0, 39.0))
    assert _rel(errs, "hip_rotation") < 2.0
    assert _rel(errs, "hip_adduction") < 1.5


def test_self_calibrated_windows_agree_on_one_set_of_statics(caplog):
    """Self-calibrated, the windows of this home walk each fit statics of their own under the first
    window's loose priors, and a knee centre 2.2 cm from the others' shifts that window's hip and knee
    flexion offsets (hip flexion 1.49, knee flexion 0.85 relative RMSE); calibrated by the windows'
    median statics, every window measures in the same frames (0.48, 0.36)."""
    from kinestream.sim import simulate
    from kinestream.sim.recording import to_recording

    sim = simulate("home", 60.0, seed=2)
    t, acc, gyr = solve.common_grid(to_recording(sim))
    opts = solve.SolveOptions(window_s=15.0, max_restarts=1)
    with caplog.at_level("INFO", logger="kinestream.estimator.solve"):
        res = solve.solve_recording_arrays(t, acc, gyr, None, opts)
    assert "the median statics of 4 windows calibrate all 4" in caplog.text
    errs = angle_errors(res.t_s, res.angles_deg, sim.truth.t_s, sim.truth.angles_deg, (1.0, 59.0))
    assert _rel(errs, "hip_flexion") < 0.9
    assert _rel(errs, "knee_flexion") < 0.6
