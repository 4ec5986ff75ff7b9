"""Windowed offline solve (paper §3.5): LM per window, hip I/E drift heuristic with restarts.

Pipeline for a recording: resample all IMUs onto the pelvis clock (:func:`common_grid`), fuse each IMU
(orientation + gyro bias), then per window (default 30 s): heading-align and identify vectors/axes
(:mod:`kinestream.estimator.init`), build the graph (:mod:`kinestream.estimator.bodymodel`), run
Levenberg–Marquardt with the paper's tolerances, apply the hip I/E drift heuristic (model.md §10.3),
and compute the 18 angles at the full sample rate. Between keyframes the estimated orientation is the
fused orientation carried by the keyframe correction (nav-side rotation, interpolated on SO(3)).

Runtime and memory (measured on the shared reference recordings, 200 Hz, 5 Hz keyframes, one drift
restart per window, a 2-core machine shared with other jobs): a 30 s gait window takes 17–21 s of
CPU (10 LM iterations, ~150 keyframes × 7 IMUs, 3 merged Python factors + 7 ``ImuFactor`` per
keyframe; the sparse elimination with the static variables in every separator dominates); the
85 s calibration task (one window, 425 keyframes) 180 s of CPU. The process peaks at ~300 MB RSS
(recording arrays, fused orientations and one window's graph); memory per window is bounded by the
window length, not the recording length.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from kinestream.conventions import JOINTS, SEGMENTS
from kinestream.estimator import frames, init
from kinestream.estimator import keys as K
from kinestream.estimator.bodymodel import (
    ModelOptions,
    StaticPriors,
    WindowData,
    build_window,
    held_axes,
    used_axes,
)
from kinestream.estimator.consensus import consensus_statics
from kinestream.estimator.statics import Statics

log = logging.getLogger(__name__)

#: The two hip-connected vectors in the pelvis IMU frame (observable only when the pelvis IMU rotates).
PELVIS_HIP_VECTORS = ("pelvis>hip_r", "pelvis>hip_l")
#: The pelvis right direction is the hip-centre line (paper Eq. 2) unless that line is further than
#: this from the pelvis hip-flexion axis, deg (then the hip centres were not observable).
PELVIS_LINE_TOL_DEG = 20.0


@dataclass(frozen=True)
class SolveOptions:
    """Offline solve settings.

    Attributes:
        window_s: window length, s (the paper cut 30 min into ~30 s subsets).
        model: graph structure and noise.
        max_iterations: LM iteration cap per run.
        rel_tol, abs_tol: LM relative / absolute error-decrease tolerances (paper: 1e-4, 1e-6; the
            relative one is 1e-3 here: the last 0.1 % of the error is a slow tail along weakly observed
            directions that costs many iterations for a very small change of the solution).
        drift_threshold_deg_s: hip I/E slope above which the drift heuristic restarts, deg/s.
        max_restarts: cap on drift restarts per window.
        lambda_floor: lower bound of the LM damping (LM starts at max(1e-3, floor)).
        lm_verbosity: GTSAM LM verbosity ("SILENT", "SUMMARY", ...; debugging only, prints to stdout).
        consensus_windows: self-calibrated, the statics that calibrate every window are the
            median over this many windows spread over the recording (all of a shorter one; see
            :mod:`~kinestream.estimator.consensus`): the survey costs at most this many extra window
            solves.
        consensus_min_windows: fewest windows for which a median means anything (fewer: the first
            window's self-calibration stands, with its loose priors).
    """

    window_s: float = 30.0
    model: ModelOptions = field(default_factory=ModelOptions)
    max_iterations: int = 40
    rel_tol: float = 1e-3
    abs_tol: float = 1e-6
    drift_threshold_deg_s: float = 0.05
    max_restarts: int = 2
    lm_verbosity: str = "SILENT"
    lambda_floor: float = 1e-3
    consensus_windows: int = 15
    consensus_min_windows: int = 3


@dataclass
class WindowResult:
    """Outcome of one window."""

    t_s: np.ndarray  #: (N,) sample times
    R: dict[str, np.ndarray]  #: segment -> (N, 3, 3) estimated IMU→nav
    statics: Statics
    error_initial: float
    error_final: float
    iterations: int
    restarts: int
    runtime_s: float
    cpu_s: float
    hip_rotation_slope_deg_s: tuple[float, float]
    converged: bool


# ----------------------------------------------------------------------------------------- data
def common_grid(recording) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Resample every IMU of a recording onto the pelvis sample times (linear interpolation).

    Returns (t_s (N,), acc seg->(N, 3) m/s², gyr seg->(N, 3) rad/s). Samples flagged INVALID are
    dropped before interpolation.
    """
    from kinestream.records import SampleFlag

    segs = recording.segments
    missing = [s for s in SEGMENTS if s not in segs]
    if missing:
        from kinestream.errors import RecordingError

        raise RecordingError(f"recording lacks segment(s) {', '.join(missing)}; the body model needs all "
                             f"seven IMUs ({', '.join(SEGMENTS)})")
    t = np.asarray(segs["pelvis"].t_s, float)
    acc, gyr = {}, {}
    for seg in SEGMENTS:
        s = segs[seg]
        ok = (np.asarray(s.flags) & int(SampleFlag.INVALID)) == 0
        ok &= np.isfinite(s.t_s) & np.all(np.isfinite(s.acc_m_s2), 1) & np.all(np.isfinite(s.gyr_rad_s), 1)
        ts = np.asarray(s.t_s)[ok]
        acc[seg] = np.column_stack([np.interp(t, ts, s.acc_m_s2[ok, i]) for i in range(3)])
        gyr[seg] = np.column_stack([np.interp(t, ts, s.gyr_rad_s[ok, i]) for i in range(3)])
    return t, acc, gyr


def fuse(t_s, acc, gyr) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Smoothed fusion per IMU: (R seg->(N, 3, 3) IMU→nav, mean gyro bias seg->(3,) rad/s)."""
    from kinestream.fusion.batch import run_batch

    R, bg = {}, {}
    for seg in SEGMENTS:
        res = run_batch(t_s, acc[seg], gyr[seg], smooth=True)
        q = res.q_wxyz
        bad = ~np.isfinite(q[:, 0])
        if bad.any():
            first = int(np.flatnonzero(~bad)[0])
            q = q.copy()
            q[bad] = q[first]
        R[seg] = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
        bg[seg] = np.nanmedian(res.gyr_bias_rad_s, axis=0)
    return R, bg


# ----------------------------------------------------------------------------------------- LM
def _lm(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, opts: SolveOptions):
    p = gtsam.LevenbergMarquardtParams()
    p.setlambdaInitial(max(1e-3, opts.lambda_floor))
    p.setlambdaFactor(10.0)
    p.setlambdaUpperBound(1e25)
    # damping floor: the weakly observable directions (vector components along a hinge axis, hip
    # centres in gait) make nearly undamped steps overshoot, and each rejected step costs a solve
    p.setlambdaLowerBound(opts.lambda_floor)
    p.setMaxIterations(opts.max_iterations)
    p.setRelativeErrorTol(opts.rel_tol)
    p.setAbsoluteErrorTol(opts.abs_tol)
    p.setLinearSolverType("MULTIFRONTAL_CHOLESKY")
    p.setVerbosityLM(opts.lm_verbosity)
    p.setOrderingType("METIS")
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, p)
    # iterate by hand: the paper's stopping rule (absolute decrease <= abs_tol or relative decrease
    # <= rel_tol) and one debug line per iteration
    err = opt.error()
    iters = 0
    while iters < opts.max_iterations:
        opt.iterate()
        iters += 1
        new_err = opt.error()
        log.debug("LM iteration %d: error %.4g, lambda %.1e", iters, new_err, opt.lambda_())
        dec = err - new_err
        err = new_err
        if not np.isfinite(new_err) or dec <= opts.abs_tol or dec <= opts.rel_tol * max(err, 1e-300):
            break
    result = opt.values()
    return result, iters, graph.error(result)


def _extract(values: gtsam.Values, kf: np.ndarray, opts: ModelOptions, pelvis_up,
             pelvis_right=None, held: dict[str, np.ndarray] | None = None) -> tuple[dict, Statics]:
    """Keyframe orientations and statics of solved ``values``; ``held``: the window's identified
    axes, of which those the model does not estimate (:func:`held_axes`) go into the statics as
    they are."""
    R_kf = {seg: np.stack([values.atPose3(K.pose(seg, k)).rotation().matrix() for k in range(len(kf))])
            for seg in SEGMENTS}
    vecs = {n: np.array(values.atPoint3(K.vector(n))) for n in K.VECTORS}
    axes = {n: np.asarray(held[n], float) for n in held_axes(opts) if held is not None and n in held}
    axes.update({n: np.array(values.atUnit3(K.axis(n)).point3()) for n in used_axes(opts)})
    gb = {s: np.array(values.atConstantBias(K.bias(s)).gyroscope()) for s in SEGMENTS}
    ab = {s: np.array(values.atConstantBias(K.bias(s)).accelerometer()) for s in SEGMENTS}
    k = axes.get("hip@pelvis")
    if k is None and pelvis_right is True:
        # no hip hinge (ModelOptions.hip_hinge off), hip centres not located: the knee axes say right
        pelvis_right = frames.knee_axes_right(R_kf, axes, pelvis_up)
    elif k is not None:
        line = vecs["pelvis>hip_r"] - vecs["pelvis>hip_l"]
        line = line / np.linalg.norm(line)
        if pelvis_right is True or np.degrees(np.arccos(np.clip(line @ k, -1.0, 1.0))) > PELVIS_LINE_TOL_DEG:
            if pelvis_right is not True:
                log.info("hip-centre line is %.0f deg from the pelvis hip axis: the pelvis IMU barely "
                         "rotated, so the hip centres are not located; pelvis right = hip axis",
                         np.degrees(np.arccos(np.clip(line @ k, -1.0, 1.0))))
            pelvis_right = k
        else:
            pelvis_right = None
    return R_kf, Statics(vecs, axes, pelvis_up, gb, ab, pelvis_right)


def interpolate_orientations(t_s: np.ndarray, kf: np.ndarray, R_kf: np.ndarray, R_init: np.ndarray
                             ) -> np.ndarray:
    """Full-rate orientations: R(t) = D(t) R_init(t), D the nav-side keyframe correction, slerped."""
    D = R_kf @ np.swapaxes(R_init[kf], 1, 2)
    if len(kf) == 1:
        return D[0] @ R_init
    slerp = Slerp(t_s[kf], Rotation.from_matrix(D))
    tt = np.clip(t_s, t_s[kf[0]], t_s[kf[-1]])
    return slerp(tt).as_matrix() @ R_init


def hip_rotation(R_pelvis, R_thigh, M_pelvis, M_thigh, side: str) -> np.ndarray:
    """Clinical hip rotation (rad), (N,), conventions.md sign."""
    from kinestream.conventions import joint_angles_rad

    joint = next(j for j in JOINTS if j.name == "hip" and j.side == side)
    return np.unwrap(joint_angles_rad(R_pelvis @ M_pelvis, R_thigh @ M_thigh, joint)[:, 2])


def _drift_correct(values: gtsam.Values, t_kf: np.ndarray, kf_count: int, statics: Statics,
                   threshold_rad_s: float) -> tuple[gtsam.Values | None, tuple[float, float]]:
    """Hip I/E drift heuristic (model.md §10.3): new initial values with zero I/E slope, or None."""
    R_kf, _ = {}, None
    for seg in SEGMENTS:
        R_kf[seg] = np.stack([values.atPose3(K.pose(seg, k)).rotation().matrix() for k in range(kf_count)])
    M = statics.frames()
    new = gtsam.Values(values)
    slopes, changed = [], False
    tt = t_kf - t_kf[0]
    for side in ("r", "l"):
        ie = hip_rotation(R_kf["pelvis"], R_kf[f"thigh_{side}"], M["pelvis"], M[f"thigh_{side}"], side)
        m, _ = np.polyfit(tt, ie, 1)
        slopes.append(float(np.degrees(m)))
        if abs(m) <= threshold_rad_s:
            continue
        changed = True
        delta = -m * tt  # wanted change of the clinical angle
        sign = 1.0 if side == "r" else -1.0
        th = f"thigh_{side}"
        for k in range(kf_count):
            x_th = values.atPose3(K.pose(th, k))
            hip_c = x_th.transformFrom(statics.vectors[f"{th}>hip_{side}"])
            z_nav = R_kf[th][k] @ M[th][:, 2]
            Rot = Rotation.from_rotvec(sign * delta[k] * z_nav).as_matrix()
            for seg in (th, f"shank_{side}", f"foot_{side}"):
                x = values.atPose3(K.pose(seg, k))
                Rn = Rot @ x.rotation().matrix()
                pn = hip_c + Rot @ (x.translation() - hip_c)
                new.update(K.pose(seg, k), gtsam.Pose3(gtsam.Rot3(Rn), pn))
                new.update(K.vel(seg, k), Rot @ values.atVector(K.vel(seg, k)))
    return (new if changed else None), (slopes[0], slopes[1])


def solve_window(data: WindowData, R_fused: dict[str, np.ndarray], priors: StaticPriors | None,
                 opts: SolveOptions, known: Statics | None = None,
                 carry: Statics | None = None, initial: init.BodyInit | None = None,
                 from_recording: bool = False) -> WindowResult:
    """Initialise, build and solve one window; returns full-rate orientations and statics.

    Args:
        data: IMU data on the common grid (raw gyro; ``data.gyr_bias`` = fusion bias).
        R_fused: fused orientations per segment (N, 3, 3).
        priors: prior means/sigmas of the statics; None = self-calibration with data-driven priors.
        known: statics to initialise from (e.g. a calibration or the previous window).
        carry: the previous window's statics: its gait hip axes start this window and hold it with
            the calibrated axis sigma, so consecutive windows share one pelvis frame.
        initial: the window's :func:`init.initialise` result if the caller has it already (same
            arguments: ``known`` vectors and non-hip axes); computed here otherwise.
        from_recording: a self-calibration (``priors`` None) from an ordinary recording rather than
            a calibration task: walking does not locate the hip centres (paper §2), so the pelvis
            right axis is the shared hip axis wherever the hips have one
            (:func:`init.hip_axis_defined`, the streaming warm-up's rule).
    """
    t0, c0 = time.perf_counter(), time.process_time()
    rate = 1.0 / float(np.median(np.diff(data.t_s)))
    gyr_c = {s: data.gyr[s] - data.gyr_bias[s] for s in SEGMENTS}
    # hip axes are always identified from the window itself: the hip is not a hinge, and the axis a
    # multi-DOF calibration task finds is not the gait flexion axis (knee and ankle axes carry over)
    axes_known = None if known is None else {n: a for n, a in known.axes.items() if not n.startswith("hip")}
    if carry is not None:
        axes_known = dict(axes_known or {})
        axes_known.update({n: a for n, a in carry.axes.items() if n.startswith("hip")})
    bi = initial if initial is not None else init.initialise(
        data.t_s, data.acc, gyr_c, R_fused, rate, None if known is None else known.vectors, axes_known)
    pelvis_up = frames.mean_up(data.acc["pelvis"]) if known is None else known.pelvis_up
    # pelvis right direction: hip-centre line unless the hips are not observable (see Statics)
    pelvis_right = None if known is None else (True if known.pelvis_right is not None else None)
    if priors is None:
        from kinestream.estimator.calibration import joint_excitation

        exc = joint_excitation(bi.R, gyr_c)
        if from_recording and init.hip_axis_defined(bi):
            pelvis_right = True
            log.info("self-calibration from walking: the hip centres are not located; pelvis right = "
                     "hip hinge axis")
        elif not all(exc[f"hip_{s}"]["well_excited"] for s in ("r", "l")):
            pelvis_right = True
            log.info("hips moved about one axis only (ratios %.2f/%.2f): pelvis right = hip hinge axis",
                     exc["hip_r"]["ratio"], exc["hip_l"]["ratio"])
    if priors is None:
        nz = opts.model.noise
        priors = StaticPriors(dict(bi.vectors), dict(bi.axes),
                              {n: nz.vector_prior_sigma for n in bi.vectors},
                              {n: nz.axis_prior_sigma for n in bi.axes})
    else:
        priors = StaticPriors(dict(priors.vectors), dict(priors.axes), dict(priors.vector_sigma),
                              dict(priors.axis_sigma), priors.acc_bias_sigma)
        for n in bi.axes:
            if n.startswith("hip"):
                priors.axes[n] = bi.axes[n]
                priors.axis_sigma[n] = (opts.model.noise.axis_prior_sigma if carry is None
                                        else opts.model.noise.axis_prior_sigma_calibrated)
    wg = build_window(data, bi.R, bi.vectors, bi.axes, priors, opts.model)
    err0 = wg.graph.error(wg.values)
    values, iters, err = _lm(wg.graph, wg.values, opts)
    _, statics = _extract(values, wg.kf_idx, opts.model, pelvis_up, pelvis_right, bi.axes)
    t_kf = data.t_s[wg.kf_idx]
    restarts = 0
    slopes = (float("nan"), float("nan"))
    thr = np.radians(opts.drift_threshold_deg_s)
    while True:
        cand, slopes = _drift_correct(values, t_kf, len(wg.kf_idx), statics, thr)
        if cand is None or restarts >= opts.max_restarts:
            break
        restarts += 1
        v2, it2, err2 = _lm(wg.graph, cand, opts)
        iters += it2
        log.debug("drift restart %d: slopes %.3f/%.3f deg/s, error %.1f -> %.1f", restarts, *slopes,
                  err, err2)
        if err2 >= 0.99 * err:
            break
        values, err = v2, err2
        _, statics = _extract(values, wg.kf_idx, opts.model, pelvis_up, pelvis_right, bi.axes)
    R_kf, statics = _extract(values, wg.kf_idx, opts.model, pelvis_up, pelvis_right, bi.axes)
    R_full = {s: interpolate_orientations(data.t_s, wg.kf_idx, R_kf[s], bi.R[s]) for s in SEGMENTS}
    runtime, cpu = time.perf_counter() - t0, time.process_time() - c0
    converged = bool(np.isfinite(err) and err <= err0)
    log.info("window %.1f-%.1f s: error %.1f -> %.1f in %d iterations, %d drift restarts, %.1f s wall, "
             "%.1f s CPU", data.t_s[0], data.t_s[-1], err0, err, iters, restarts, runtime, cpu)
    return WindowResult(data.t_s, R_full, statics, err0, err, iters, restarts, runtime, cpu, slopes,
                        converged)


def window_frames(res: WindowResult) -> dict[str, np.ndarray]:
    """Anatomical M of all segments for a solved window; foot frames from the window's mean ankle
    pose while the feet move (:func:`frames.foot_frame`)."""
    M = res.statics.frames()
    dt = float(np.median(np.diff(res.t_s)))
    for s in ("r", "l"):
        M[f"foot_{s}"] = frames.foot_frame(res.R[f"shank_{s}"], frames.ankle_shank(M, s), res.R[f"foot_{s}"],
                                           dt)
    return M


def window_slices(n: int, rate_hz: float, window_s: float) -> list[slice]:
    """Contiguous windows of about ``window_s``; a short tail (< half a window) joins the last one."""
    w = max(2, int(round(window_s * rate_hz)))
    starts = list(range(0, n, w))
    if len(starts) > 1 and n - starts[-1] < w // 2:
        starts.pop()
    return [slice(s, (starts[i + 1] if i + 1 < len(starts) else n)) for i, s in enumerate(starts)]


@dataclass
class SolveResult:
    """Angles of a recording and per-window diagnostics."""

    t_s: np.ndarray
    angles_deg: np.ndarray
    windows: list[WindowResult]


def window_data(t, acc, gyr, bias_g, sl: slice) -> WindowData:
    return WindowData(t[sl], {s: acc[s][sl] for s in SEGMENTS}, {s: gyr[s][sl] for s in SEGMENTS},
                      dict(bias_g))


def survey_windows(n: int, most: int) -> list[int]:
    """Indices of at most ``most`` of ``n`` windows, spread evenly from the first to the last."""
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(n, most))})


def solve_arrays(t, acc, gyr, priors: StaticPriors | None, known: Statics | None, opts: SolveOptions,
                 progress: Callable[[int, int], None] | None = None, consensus: bool = False) -> SolveResult:
    """Solve a whole recording given on the common grid.

    ``consensus`` (a self-calibration; ``priors`` and ``known`` the first window's): a survey of
    windows spread over the recording (:func:`survey_windows`, ``SolveOptions.consensus_windows``)
    is solved first; the median of their statics (:func:`consensus.consensus_statics`) then serves
    as the calibration of every window, with calibration-strength priors, so that every window
    measures its angles in the same anatomical frames.
    """
    R_f, bg = fuse(t, acc, gyr)
    rate = 1.0 / float(np.median(np.diff(t)))
    slices = window_slices(len(t), rate, opts.window_s)

    def solve(i: int, priors_i: StaticPriors | None, known_i: Statics | None,
              carry: Statics | None) -> WindowResult:
        sl = slices[i]
        return solve_window(window_data(t, acc, gyr, bg, sl), {s: R_f[s][sl] for s in SEGMENTS}, priors_i,
                            opts, known_i, carry)

    survey = survey_windows(len(slices), opts.consensus_windows) if (
        consensus and len(slices) >= opts.consensus_min_windows) else []
    total = len(survey) + len(slices)
    surveyed: list[WindowResult] = []
    for i in survey:
        surveyed.append(solve(i, priors, known, surveyed[-1].statics if surveyed else None))
        if progress is not None:
            progress(len(surveyed), total)
    if surveyed:
        known = consensus_statics([r.statics for r in surveyed])
        priors = priors_from_statics(known, opts.model)
        log.info("self-calibration: the median statics of %d windows calibrate all %d", len(surveyed),
                 len(slices))
    results: list[WindowResult] = []
    for i in range(len(slices)):
        results.append(solve(i, priors, known, results[-1].statics if results else None))
        if progress is not None:
            progress(len(survey) + i + 1, total)
    # frames per window (from that window's statics): measured on s01-treadmill, keeping the first
    # window's frames for all windows raised the knee flexion error (1.20 -> 1.47 deg); the foot
    # frames follow the window's ankle frames too (a simulated 10-minute home walk, self-calibrated:
    # with the first window's foot frames for all windows, ankle rotation 0.89 -> 1.13 deg)
    out = np.full((len(t), 18), np.nan)
    for sl, res in zip(slices, results, strict=True):
        out[sl] = frames.joint_angles_deg(res.R, window_frames(res))
    return SolveResult(t, out, results)


def priors_from_statics(st: Statics, opts: ModelOptions, vector_sigma: float | None = None,
                        unlocated_sigma: float | None = None, axis_sigma: float | None = None,
                        acc_bias_sigma: float | None = None) -> StaticPriors:
    """Priors centred on known statics: every IMU→joint vector gets ``vector_sigma``.

    The paper's augmentation 1 holds only the four hip-connected vectors; holding the knee and
    ankle vectors too keeps the femur and tibia frames (their long axes come from these vectors)
    on the calibrated ones, which the gait windows otherwise move 2–6 cm toward a functional fit.

    When the statics say the hip centres were not located in the pelvis IMU frame (``pelvis_right``
    set: the pelvis IMU barely rotated, as in a calibration task done standing), the two pelvis→hip
    vectors are only a starting point and get ``unlocated_sigma`` instead: held tight, a wrong hip
    centre makes the pelvis rotation accelerate it wrongly in every stride, and the legs'
    orientations absorb that as a within-stride tilt error.

    The axes get ``axis_sigma`` (default: ``axis_prior_sigma_hinge_calibrated``; :func:`solve_window`
    replaces the hip axes by the window's own). The accelerometer biases get ``acc_bias_sigma``
    (default: ``bias_acc_sigma_calibrated``; see there why a loose one costs the knee flexion offset).
    """
    nz = opts.noise
    vs = nz.vector_prior_sigma_calibrated if vector_sigma is None else vector_sigma
    us = nz.vector_prior_sigma if unlocated_sigma is None else unlocated_sigma
    ax = nz.axis_prior_sigma_hinge_calibrated if axis_sigma is None else axis_sigma
    loose = set() if st.pelvis_right is None else set(PELVIS_HIP_VECTORS)
    return StaticPriors(dict(st.vectors), dict(st.axes),
                        {n: (us if n in loose else vs) for n in st.vectors},
                        {n: ax for n in st.axes},
                        nz.bias_acc_sigma_calibrated if acc_bias_sigma is None else acc_bias_sigma)


__all__ = ["SolveOptions", "Statics", "WindowResult", "SolveResult", "common_grid", "fuse", "solve_window",
           "solve_arrays", "window_frames", "priors_from_statics", "window_slices", "replace"]


def solve_recording_arrays(t, acc, gyr, calibration=None, opts: SolveOptions | None = None,
                           progress: Callable[[int, int], None] | None = None) -> SolveResult:
    """The offline method on a recording on the common grid.

    With a :class:`~kinestream.estimator.calibration.Calibration`, every window starts from its
    statics and gets priors on them (tight on every located vector: paper augmentation 1 extended to
    the knee and ankle vectors, see :func:`priors_from_statics`).
    Without one, the first window is solved with data-driven priors and its statics then play the
    calibration's role in a survey of windows, whose median statics then calibrate all windows
    (``consensus`` of :func:`solve_arrays`).
    """
    opts = opts or SolveOptions()
    if calibration is None:
        rate = 1.0 / float(np.median(np.diff(t)))
        first = window_slices(len(t), rate, opts.window_s)[0]
        R_f, bg = fuse(t[first], {s: acc[s][first] for s in SEGMENTS}, {s: gyr[s][first] for s in SEGMENTS})
        res0 = solve_window(window_data(t, acc, gyr, bg, first), R_f, None, opts, from_recording=True)
        known = res0.statics
        nz = opts.model.noise
        priors = priors_from_statics(known, opts.model, vector_sigma=nz.vector_prior_sigma,
                                     axis_sigma=nz.axis_prior_sigma_calibrated,
                                     acc_bias_sigma=nz.bias_acc_sigma)
        log.warning("no calibration: self-calibrated from the first %.0f s", t[first][-1] - t[first][0])
    else:
        known = calibration.statics
        priors = priors_from_statics(known, opts.model)
    return solve_arrays(t, acc, gyr, priors, known, opts, progress, consensus=calibration is None)
