"""Fixed-lag streaming estimation on the body model: live and refined angles from one smoother.

Input is the common sample grid (one step per pelvis sample: all seven IMUs resampled to the pelvis
time, their raw specific force and rate, and the streaming fusion orientation and gyro bias of each
IMU). Output is :class:`~kinestream.records.JointAngles` in two stages:

* **live**: at ``live_rate_hz`` (every n-th grid step), as soon as the step arrives: the fused
  orientation of each IMU carried by that IMU's newest keyframe correction
  ``D = R_smoothed(k) R_fused(k)^T`` (a nav-side rotation), so the latency is the grid and fusion
  latency only, never a smoother update;
* **refined**: every grid step once its keyframes leave the fixed-lag window: the corrections of the
  two bracketing keyframes, as estimated by the smoother just before they are marginalised, are
  interpolated on SO(3) (same rule as the offline solve's ``interpolate_orientations``).

Phases (:class:`~kinestream.records.CalibrationState`):

1. **warm-up** (state ``none``, no angles yet): ``init_s`` (with known statics) or ``selfcal_s``
   (self-calibration) seconds are buffered, then :func:`~kinestream.estimator.warmup.identify_warmup`
   aligns the IMU headings and, without known statics, identifies the IMU→joint vectors and hinge
   axes in batch from that buffer, and refines both by the offline solve's batch LM over the same
   buffer (``warmup_refine``). This runs on a background thread; streaming starts
   ``warmup_refine_wait`` warm-up lengths after the buffer and catches up the steps that arrived
   meanwhile.
2. **streaming**: a GTSAM ``IncrementalFixedLagSmoother`` (iSAM2 with marginalisation) runs on
   keyframes (``keyframe_rate_hz``) with the estimator's builders
   (:func:`~kinestream.estimator.bodymodel.add_imu_factor`,
   :func:`~kinestream.estimator.bodymodel.add_keyframe_factors`,
   :func:`~kinestream.estimator.bodymodel.add_static_factors`,
   :func:`~kinestream.estimator.bodymodel.add_gauge`).
   The static variables (vectors, axes, biases) get the newest timestamp on every update, so they are
   never marginalised; the buffered warm-up keyframes are fed first, so the refined stream covers
   the warm-up too. State ``provisional`` after a self-calibration, ``calibrated`` with known statics
   or once a self-calibration has streamed ``converge_s`` seconds.
3. **re-anchoring** (after a re-calibration, and as a safety net after a numerical failure): the
   smoother is restarted from its current estimate: statics with priors at their current values,
   every IMU pose of the newest keyframe with a prior (relative headings kept) and the pelvis pose
   as the gauge. There is no periodic re-anchor: its tight pose priors sit on the newest, not yet
   smoothed keyframe and froze its relative-heading error in (calibrated s01-home, 60 s period:
   hip flexion and ankle offsets moved 1.5 deg within 20 s of each re-anchor), and the statics'
   information does not need a bound (it grows about linearly in all directions; a mounting change
   is handled by the re-calibration). The window is bounded by the fixed lag and iSAM2 reuses the
   slots of removed factors, so memory stays flat however long it runs.

Why iSAM2 (IncrementalFixedLagSmoother) and not the batch fixed-lag smoother: each keyframe adds
~19 Python ``CustomFactor`` s; the batch smoother relinearises the whole window (≈ 19 × window
keyframes factors) on every update, iSAM2 only the new factors and the variables whose linearisation
point moved more than ``relinearize_threshold``. Measured figures are printed by
``python -m kinestream.bench pipeline``.

Hip rotation's slow part is held by :mod:`kinestream.estimator.hip_rotation`; the settings are
:class:`~kinestream.estimator.streaming_options.StreamingOptions`.

Quality: ``std_deg`` is the marginal standard deviation of each angle from the joint marginal
covariance of the proximal and distal IMU rotations (the smoother's window linearised at its
estimate, all other variables eliminated, recomputed every ``quality_every_s``), mapped through the
Jacobian of the X-Y-Z decomposition.
``observable`` is False for the rotation and adduction DOFs of a hip or ankle while the relative
angular velocity over the last ``observability_s`` is nearly single-axis (its second singular value
below ``observability_ratio`` of the first): with 1-DOF motion a ball joint's axial rotation is not
identified (paper §2). Everything is False before the first calibration.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from kinestream.conventions import GRAVITY, JOINTS, SEGMENTS, joint_angles_rad, joint_slice
from kinestream.estimator import frames, init, so3
from kinestream.estimator import keys as K
from kinestream.estimator import recalibration as recal
from kinestream.estimator.background import in_background
from kinestream.estimator.bodymodel import (
    StaticPriors,
    WindowData,
    add_gauge,
    add_imu_factor,
    add_keyframe_factors,
    add_static_factors,
    chain_positions,
    used_axes,
)
from kinestream.estimator.hip_rotation import HipRotationAnchor, hip_rotation_factor, hip_rotation_rad
from kinestream.estimator.keyframes import preintegrate
from kinestream.estimator.mounting_watch import COLUMNS_OF, MountingWatch, Recalibration, describe
from kinestream.estimator.noise import iso, preintegration_params
from kinestream.estimator.solve import (
    PELVIS_LINE_TOL_DEG,
    Statics,
)
from kinestream.estimator.streaming_options import StreamingOptions
from kinestream.estimator.warmup import (
    KNEE_HINGE_MAX_RATIO,
    WarmupData,
    WarmupFit,
    WarmupJob,
    carried_axes,
    held_axis_sigma,
    identify_warmup,
    knee_fits,
    steps_per_keyframe,
    warmup_data,
    warmup_slice,
)
from kinestream.records import CalibrationState, GridStep, JointAngles

log = logging.getLogger(__name__)

_NSEG = len(SEGMENTS)
_SEG_INDEX = {s: i for i, s in enumerate(SEGMENTS)}


# ------------------------------------------------------------------------------------ angle helpers
def _probe_signs() -> np.ndarray:
    """Sign of (a, b, c) per joint, read from the shared conventions (never restated here)."""
    out = np.zeros((len(JOINTS), 3))
    I3 = np.eye(3)
    for j, joint in enumerate(JOINTS):
        for d, ax in enumerate("xyz"):
            R = Rotation.from_euler(ax.upper(), 0.1).as_matrix()
            out[j, d] = np.sign(joint_angles_rad(I3, R, joint)[d])
    return out


_SIGNS = _probe_signs()
#: sign of the clinical hip rotation relative to c, per side (from the shared conventions)
_HIP_SIGN = {j.side: float(_SIGNS[i][2]) for i, j in enumerate(JOINTS) if j.name == "hip"}
_PROX = np.array([_SEG_INDEX[j.proximal] for j in JOINTS])
_DIST = np.array([_SEG_INDEX[j.distal] for j in JOINTS])
#: Rows of an anatomical frame stack M: the seven segments (SEGMENTS order), then the ankles' shank
#: frames (:data:`frames.ANKLE_SHANK`, right then left).
_FRAME_ROWS = SEGMENTS + tuple(frames.ANKLE_SHANK[s] for s in ("r", "l"))
_ANKLE_ROW = {s: _FRAME_ROWS.index(frames.ANKLE_SHANK[s]) for s in ("r", "l")}
#: Per joint, the row of M that holds its proximal frame (the ankles: their shank frames).
_PROX_ROW = np.array([_ANKLE_ROW[j.side] if j.name == "ankle" else _SEG_INDEX[j.proximal] for j in JOINTS])
#: Per segment, its parent in the chain and the axes of the joint between them (parent's, own).
_PARENT = {f"{seg}_{s}": (par, (f"{j}@{par}" if par == "pelvis" else f"{j}_{s}@{par}"), f"{j}_{s}@{seg}_{s}")
           for s in ("r", "l")
           for seg, par, j in (("thigh", "pelvis", "hip"), ("shank", f"thigh_{s}", "knee"),
                               ("foot", f"shank_{s}", "ankle"))}


def _jointed(present: frozenset[str]) -> frozenset[str]:
    """The segments of ``present`` that share a joint with another segment of ``present``.

    Only they get an angular-velocity variable at a keyframe: it serves the hinge factors. An
    isolated segment's (a pelvis whose legs have no variables, a foot without its shank) would be
    tied by its angular-velocity factor to the static gyro bias alone, adding no information; and
    iSAM2 can merge such a variable into the clique of the bias, which is never marginalised, so the
    fixed-lag smoother then fails to marginalise it ("remove variables ... not unused"; the
    pelvis-only smoother of the qmt full-body recording: 10 re-anchors in 100 s with a 4 s lag).
    """
    out: set[str] = set()
    for seg in present - {"pelvis"}:
        if _PARENT[seg][0] in present:
            out |= {seg, _PARENT[seg][0]}
    return frozenset(out)



def angles_deg(R_seg: np.ndarray, M: np.ndarray) -> np.ndarray:
    """(N, 18) joint angles, degrees, conventions.md order and signs.

    Args:
        R_seg: (N, 7, 3, 3) IMU→nav orientations, SEGMENTS order.
        M: (9, 3, 3) anatomical frames in their IMU frames (columns x, y, z), rows
            :data:`_FRAME_ROWS` (the seven segments, then the ankles' shank frames).
    """
    A_prox = R_seg[:, _PROX] @ M[_PROX_ROW][None]  # anatomical → nav
    A_dist = R_seg[:, _DIST] @ M[_DIST][None]
    rel = np.swapaxes(A_prox, -1, -2) @ A_dist  # (N, 6, 3, 3)
    # JOINTS order is the column order (joint_slice(JOINTS[j]) = 3j … 3j + 2)
    return np.degrees(so3.euler_xyz(rel) * _SIGNS).reshape(len(rel), 18)


def _euler_rate_inverse(abc: np.ndarray) -> np.ndarray:
    """(3, 3) map from a body-frame (distal) small rotation to (da, db, dc) of R = Rx(a)Ry(b)Rz(c)."""
    _, b, c = abc
    Rz = Rotation.from_euler("Z", c).as_matrix()
    Ry = Rotation.from_euler("Y", b).as_matrix()
    cols = np.column_stack([Rz.T @ Ry.T @ np.array([1.0, 0, 0]), Rz.T @ np.array([0, 1.0, 0]),
                            np.array([0, 0, 1.0])])
    return np.linalg.pinv(cols)


def _rel_correction(D_a: np.ndarray, D_b: np.ndarray, t_a: float, t_b: float, t: np.ndarray) -> np.ndarray:
    """(len(t), 7, 3, 3) corrections slerped between keyframe corrections D_a (t_a) and D_b (t_b)."""
    if t_b <= t_a:
        return np.broadcast_to(D_b, (len(t), _NSEG, 3, 3)).copy()
    return so3.slerp(D_a, D_b, (np.clip(t, t_a, t_b) - t_a) / (t_b - t_a))


def _realigned(D: np.ndarray, idf: recal.Identified, changed: frozenset[str]) -> np.ndarray:
    """Heading corrections D (7, 3, 3) with those of the re-identified IMUs in ``changed`` (but the
    pelvis) replaced: the re-identification aligned them to the pelvis' fused frame, and the pelvis
    keeps its own correction D[0]."""
    out = D.copy()
    for seg in changed - {"pelvis"}:
        i = _SEG_INDEX[seg]
        out[i] = _project_so3(D[0] @ idf.R_end[i] @ idf.R_fused_end[i].T)
    return out


def _project_so3(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt



def _foot_frames(R: dict[str, np.ndarray], M: dict[str, np.ndarray], dt_s: float) -> dict[str, np.ndarray]:
    """Both feet's anatomical frames from warm-up orientations R (sample spacing ``dt_s``, s) and the
    shank frames in M."""
    return {f"foot_{s}": frames.foot_frame(R[f"shank_{s}"], frames.ankle_shank(M, s), R[f"foot_{s}"], dt_s)
            for s in ("r", "l")}


# ------------------------------------------------------------------------------------ the estimator
@dataclass
class _Keyframe:
    k: int
    t_s: float
    step_index: int  # index of the grid step in the step buffer numbering
    R_fused: np.ndarray  # (7, 3, 3)
    D: np.ndarray | None = None  # (7, 3, 3) latest correction estimate
    stamp: float = math.nan  # smoother timestamp of its keys (start of its marginalisation block)
    present: frozenset[str] = frozenset(SEGMENTS)  # segments with variables at this keyframe


class StreamingEstimator:
    """Warm-up, then a fixed-lag iSAM2 smoother on keyframes; emits live and refined angles.

    Args:
        opts: :class:`StreamingOptions`.
        statics: known vectors/axes/pelvis up (from a calibration file or persisted state); None
            to self-calibrate.
        statics_state: calibration state to report for known statics (``calibrated`` for a
            calibration file, the persisted state when resuming).
        foot_M: optional persisted foot anatomical frames (segment -> (3, 3)); otherwise they are
            taken from the warm-up's mean ankle pose (as the offline solve does per window).

    Call :meth:`push` with each :class:`GridStep` in time order; it returns the angles that became
    ready. Call :meth:`finish` at the end of the data to flush the refined stream.
    """

    def __init__(self, opts: StreamingOptions | None = None, statics: Statics | None = None,
                 statics_state: CalibrationState = CalibrationState.CALIBRATED,
                 foot_M: dict[str, np.ndarray] | None = None) -> None:
        self.opts = opts if opts is not None else StreamingOptions()
        self.known = statics
        self.state = CalibrationState.NONE
        self._known_state = statics_state
        self._foot_M = foot_M
        self._warm: list[GridStep] = []
        self._warmup_job: WarmupJob | None = None
        self._backlog: collections.deque[GridStep] = collections.deque()  # steps not yet streamed
        self._warm_left = 0  # warm-up steps among them (they carry the warm-up's heading offsets)
        self._warm_moving: collections.deque[bool] = collections.deque()
        self._R_last: np.ndarray | None = None
        self.drift = HipRotationAnchor(self.opts.hip_drift_window_s, self.opts.hip_drift_threshold_deg_s)
        self.drift_factors = 0
        self._moving_n = 0
        self._steps: collections.deque[GridStep] = collections.deque()  # not yet refined
        self._step_count = 0
        self._kfs: collections.deque[_Keyframe] = collections.deque()  # in the smoother window
        self._last_refined_kf: _Keyframe | None = None
        self._smoother: gtsam.IncrementalFixedLagSmoother | None = None
        self._pparams = preintegration_params(self.opts.model.noise, GRAVITY)
        self._k = -1
        self._stream_t0 = math.nan
        self._last_quality_t = -math.inf
        self._std_deg = np.full(18, np.nan)
        self._M: np.ndarray | None = None
        self._statics: Statics | None = None
        self._bias = np.zeros((_NSEG, 3))
        self._acc_bias = np.zeros((_NSEG, 3))
        self._D_live = np.broadcast_to(np.eye(3), (_NSEG, 3, 3)).copy()
        self._relw: collections.deque[np.ndarray] = collections.deque()
        self._observable = np.zeros(18, dtype=bool)
        self._pending_pos: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.updates = 0
        self.restarts = 0
        self.failures = 0
        self.warmup_runtime_s = math.nan
        self.warmup_data_s = math.nan
        self.rate_hz = math.nan
        self._spk = 20
        self._live_every = 2
        self._absent_at_start: frozenset[str] = frozenset()
        self._nan_cols = np.zeros(18, dtype=bool)
        self._doubtful_cols = np.zeros(18, dtype=bool)
        # joints of the legs that fail the model fit: angles from the fused orientations, carried by
        # the warm-up identification's heading corrections (SEGMENTS order) in the anatomical frames
        # of the identification, not from the smoother's orientations and statics
        self._fused_cols = np.zeros(18, dtype=bool)
        self._D_fused = np.broadcast_to(np.eye(3), (_NSEG, 3, 3)).copy()
        self._M_fused: np.ndarray | None = None
        self._unfit_segs: frozenset[str] = frozenset()  # their IMUs get no smoother variables
        #: warm-up data against the body model: knee hinge ratios and the knees that failed
        self.model_fit: dict = {"knee_hinge_ratio": {}, "unfit": []}
        self._last_present: frozenset[str] = frozenset(SEGMENTS)
        # donning / slip (see the module docstring of estimator/recalibration.py)
        self._watch = MountingWatch(self.opts.recal)
        self._anchor_loose: frozenset[str] = frozenset()  # re-calibrated IMUs at the next anchor
        self._recalibrated = False
        self._pelvis_recalibrated = False
        self._hip_axis_defined = True  # whether the warm-up's hips had a dominant rotation axis
        self._calibrated_names: set[str] = set()  # statics still calibrated while others are re-identified
        self.recalibrations = 0
        self.last_recalibration: dict | None = None

    # ----------------------------------------------------------------------------- public
    @property
    def statics(self) -> Statics | None:
        """Current static estimates (None before the warm-up ends)."""
        return self._statics

    @property
    def foot_frames(self) -> dict[str, np.ndarray] | None:
        """Foot anatomical frames in the foot IMU frames (None before the warm-up ends)."""
        return self._foot_M

    @property
    def window_keyframes(self) -> int:
        """Keyframes currently in the smoother window."""
        return len(self._kfs)

    @property
    def buffered_steps(self) -> int:
        """Grid steps held (warm-up buffer, steps not yet caught up, steps waiting to be refined)."""
        job = self._warmup_job
        return len(self._warm) + len(self._backlog) + len(self._steps) + (len(job.warm) if job else 0)

    def push(self, step: GridStep) -> list[JointAngles]:
        """Consume one grid step; returns the live and refined angles that became ready."""
        if self._smoother is None:
            if self._warmup_job is not None:
                self._backlog.append(step)
                if step.t_s < self._warmup_job.start_t_s:
                    return []
                return self._start_from_job()
            self._warm.append(step)
            rates = [float(np.linalg.norm(step.gyr[i] - step.gyr_bias[i])) for i in range(1, _NSEG)
                     if SEGMENTS[i] not in step.missing]
            moving = bool(rates) and max(rates) > self.opts.motion_rate_rad_s
            self._warm_moving.append(moving)
            self._moving_n += moving
            o = self.opts
            while len(self._warm) > 2 and self._warm[-1].t_s - self._warm[0].t_s > o.max_warmup_s:
                self._warm.pop(0)  # no motion for a long time: keep a sliding buffer
                self._moving_n -= self._warm_moving.popleft()
            need = o.selfcal_s if self.known is None else o.init_s if o.warmup_refine else o.init_unrefined_s
            span = step.t_s - self._warm[0].t_s
            moving_s = self._moving_n * span / max(1, len(self._warm) - 1)
            if span < need or moving_s < min(o.min_motion_s, need):
                return []
            return self._warm_up()
        if self._backlog:
            self._backlog.append(step)
            return self._catch_up(self.opts.catchup_steps)
        return self._stream(step)

    def finish(self) -> list[JointAngles]:
        """End of data: the remaining window is emitted as refined angles."""
        out: list[JointAngles] = []
        if self._smoother is None and self._warmup_job is None:
            if len(self._warm) < 40:
                log.warning("stream ended during the warm-up (%d steps): no angles", len(self._warm))
                return out
            out += self._warm_up()
        if self._warmup_job is not None:
            out += self._start_from_job()
        out += self._catch_up(len(self._backlog))
        while self._kfs:
            kf = self._kfs[0]
            self._read_estimate(kf)
            out += self._refine_up_to(kf)
            self._kfs.popleft()
        # steps after the last keyframe: hold the last correction
        if self._steps and self._last_refined_kf is not None:
            steps = list(self._steps)
            self._steps.clear()
            out += self._refined_angles(steps, self._last_refined_kf.D, self._last_refined_kf.D,
                                        self._last_refined_kf.t_s, self._last_refined_kf.t_s)
        return out

    def statics_doc(self) -> dict:
        """JSON-able snapshot of the static state (for persistence)."""
        st = self._statics
        if st is None:
            return {}
        return {
            "schema": "kinestream-streaming-state/1",
            "state": self.state.value,
            "vectors_m": {k: np.asarray(v).tolist() for k, v in st.vectors.items()},
            "axes": {k: np.asarray(v).tolist() for k, v in st.axes.items()},
            "pelvis_up": np.asarray(st.pelvis_up).tolist(),
            "gyr_bias_rad_s": {k: np.asarray(v).tolist() for k, v in st.gyr_bias.items()},
            "acc_bias_m_s2": {k: np.asarray(v).tolist() for k, v in st.acc_bias.items()},
            "foot_frames": {k: np.asarray(v).tolist() for k, v in (self._foot_M or {}).items()},
        }

    # ----------------------------------------------------------------------------- warm-up
    def _warm_up(self) -> list[JointAngles]:
        """The warm-up buffer is complete: identify (and refine on a background thread), then start."""
        warm = self._warm
        self._warm = []
        data = warmup_data(warm)
        if data.absent:
            log.warning("no data from %s during the warm-up: the joints they belong to are NaN%s",
                        ", ".join(sorted(data.absent)), "" if self.known is not None else
                        " and stay so in this run (not calibrated: restart once the IMUs are worn)")
        if self.opts.warmup_refine and not data.absent:
            start = data.t[-1] + self.opts.warmup_refine_wait * (data.t[-1] - data.t[0])
            job = in_background(identify_warmup, data, self.opts, self.known, name="warm-up")
            self._warmup_job = WarmupJob(warm, data, job, start)
            return []
        return self._start(warm, data, identify_warmup(data, self.opts, self.known))

    def _start_from_job(self) -> list[JointAngles]:
        """Start from the background warm-up identification (waits for it if it is not done)."""
        job = self._warmup_job
        self._warmup_job = None
        return self._start(job.warm, job.data, job.future.result())

    def _catch_up(self, n: int) -> list[JointAngles]:
        """Stream up to ``n`` buffered steps (the warm-up's first, with their heading offsets).

        Their refined angles are emitted; live ones only from the step that empties the buffer on:
        a live record promises the newest state, and these steps are seconds old (the refined
        stream covers them)."""
        out: list[JointAngles] = []
        b = self._backlog
        if not self.opts.realtime:
            n = len(b)  # no live deadline to keep
        for _ in range(min(n, len(b))):
            got = self._stream(b.popleft())
            out += got if not self._backlog else [a for a in got if a.stage != "live"]
            if self._warm_left:
                self._warm_left -= 1
                if not self._warm_left:
                    self._warm_D = {}
        return out

    def _start(self, warm: list[GridStep], data: WarmupData, fit: WarmupFit) -> list[JointAngles]:
        """Statics, frames and heading corrections from the warm-up identification; the warm-up steps
        are then streamed (caught up)."""
        algebraic, bi, identify_cpu_s = fit.algebraic, fit.refined, fit.cpu_s
        if fit.first:
            log.warning("warm-up not refined: streaming from its last %.1f s (no angles before %.2f s)",
                        warm[-1].t_s - warm[fit.first].t_s, warm[fit.first].t_s)
            warm, data = warm[fit.first:], warmup_slice(data, fit.first)

        t0 = time.perf_counter()
        t, acc, gyr_c, Rf, bias, absent, rate = (data.t, data.acc, data.gyr_c, data.Rf, data.bias,
                                                 data.absent, data.rate)
        self._absent_at_start = absent
        self.rate_hz = rate
        self._spk = steps_per_keyframe(rate, self.opts.keyframe_rate_hz)
        self._live_every = max(1, int(round(rate / self.opts.live_rate_hz)))
        self.warmup_data_s = float(t[-1] - t[0])
        known = self.known
        axes_known = carried_axes(self.known)
        self._set_unpublished(absent)
        self._check_model_fit(bi)
        self._hip_axis_defined = init.hip_axis_defined(bi)
        if known is not None and known.pelvis_up is not None:
            pelvis_up = np.asarray(known.pelvis_up, float)
        elif "pelvis" in absent:
            pelvis_up = np.array([0.0, 0.0, 1.0])  # placeholder: the hips are not published
        else:
            pelvis_up = frames.mean_up(acc["pelvis"])
        nz = self.opts.model.noise
        # Axes and accelerometer biases are held with a calibration file's sigmas when they come from
        # one, and also when the batch LM refined a self-calibration over the warm-up: with the
        # identification's loose sigmas the smoother re-learnt the axes from its first seconds (the
        # first statics refresh of self-calibrated s01-treadmill turned the right knee axis in the
        # thigh IMU by 9 deg: a 12 deg jump of hip adduction). The vectors of a self-calibration
        # keep the loose sigma: a warm-up can place a knee centre centimetres along its axis, and
        # held, that offset took 5 minutes instead of one to leave (docs/accuracy.md).
        held = known is not None or fit.by_batch
        vsig = {n: nz.vector_prior_sigma_calibrated if known is not None else nz.vector_prior_sigma
                for n in bi.vectors}
        asig = {n: held_axis_sigma(n, nz) if held else nz.axis_prior_sigma for n in bi.axes}
        self.state = CalibrationState.PROVISIONAL if known is None else CalibrationState(self._known_state)
        for i, seg in enumerate(SEGMENTS):
            self._bias[i] = bias[seg]
            if known is not None and seg in known.acc_bias:
                self._acc_bias[i] = known.acc_bias[seg]
            elif known is None and seg in fit.acc_bias:  # the biases the refinement's orientations fit
                self._bias[i] = fit.gyr_bias[seg]
                self._acc_bias[i] = fit.acc_bias[seg]
        self._statics = Statics({n: np.asarray(v, float) for n, v in bi.vectors.items()},
                                {n: np.asarray(v, float) for n, v in bi.axes.items()}, pelvis_up,
                                {s: self._bias[i].copy() for i, s in enumerate(SEGMENTS)},
                                {s: self._acc_bias[i] for i, s in enumerate(SEGMENTS)})
        # held accelerometer biases as in the offline solve (see NoiseParams.bias_acc_sigma_calibrated:
        # a loose prior lets them absorb IMU tilt)
        self._priors = StaticPriors(dict(self._statics.vectors), dict(self._statics.axes), vsig, asig,
                                    nz.bias_acc_sigma_calibrated if held else None)
        M = frames.static_frames(self._statics.vectors, self._statics.axes, pelvis_up)
        if self._foot_M is None:
            self._foot_M = _foot_frames(bi.R, M, 1.0 / rate)
        # heading offsets of the fused orientations at the first warm-up step: initial corrections
        D0 = np.stack([bi.R[seg][0] @ Rf[seg][0].T for seg in SEGMENTS])
        self._D_live = np.stack([bi.R[seg][-1] @ Rf[seg][-1].T for seg in SEGMENTS])
        self._R_last = np.stack([bi.R[seg][-1] for seg in SEGMENTS])
        self._update_M()
        if self._fused_cols.any():
            # the smoother will not correct these legs' headings: the warm-up's drift estimate would
            # be extrapolated for ever, so they are identified again with constant relative headings
            held = init.initialise(t, acc, gyr_c, Rf, rate, None if known is None else known.vectors,
                                   axes_known, absent=absent, drift=False)
            self._D_fused = np.stack([held.R[seg][-1] @ Rf[seg][-1].T for seg in SEGMENTS])
            self._M_fused = self._held_frames(held, pelvis_up)
        self.warmup_runtime_s = identify_cpu_s + time.perf_counter() - t0
        log.info("warm-up over %.1f s of data (%s): %.2f s (identification %.2f s CPU)", t[-1] - t[0],
                 self.state.value, self.warmup_runtime_s, identify_cpu_s)
        self._stream_t0 = warm[-1].t_s
        # replay the buffered warm-up steps through the smoother, with per-step heading offsets
        out: list[JointAngles] = []
        self._warm_D = {id(s): np.stack([bi.R[seg][j] @ Rf[seg][j].T for seg in SEGMENTS])
                        for j, s in enumerate(warm) if j % self._spk == 0}
        self._D_init = D0
        ro = self.opts.recal
        reference = None
        moving_frac = float(np.mean([bool(m) for m in self._warm_moving])) if self._warm_moving else 0.0
        if known is None and moving_frac >= ro.min_moving_fraction:
            # the self-calibration's algebraic identification is the reference of later mounting
            # checks (same method, same biases; the batch refinement would differ from them by its
            # own method's bias)
            foot_alg = _foot_frames(algebraic.R, frames.static_frames(algebraic.vectors, algebraic.axes,
                                                                      pelvis_up), 1.0 / rate)
            reference = recal.Identified(
                {n: np.asarray(v, float) for n, v in algebraic.vectors.items()},
                {n: np.asarray(v, float) for n, v in algebraic.axes.items()}, np.asarray(pelvis_up, float),
                foot_alg, np.stack([algebraic.R[seg][-1] for seg in SEGMENTS]),
                np.stack([Rf[seg][-1] for seg in SEGMENTS]), absent, 0.0, None,
                {k: (float(j.rms_m_s2), float(j.axis_ratio)) for k, j in algebraic.joints.items()})
        self._watch.start(rate, warm[-1].t_s, absent, reference)
        # the warm-up steps first, then those that arrived during a background refinement
        self._backlog.extendleft(reversed(warm))
        self._warm_left = len(warm)
        return out + self._catch_up(self.opts.catchup_steps)

    def _set_unpublished(self, absent: frozenset[str]) -> None:
        """Columns never published, and columns flagged not observable, for IMUs absent at warm-up.

        With known statics only the joints of the absent IMUs are lost (NaN through ``missing``). A
        self-calibration cannot place the joint centres next to an absent IMU: a thigh or shank
        absent leaves its leg's anatomical frames undetermined (all three joints of that side NaN;
        with a thigh absent the pelvis axis comes from one hip, so the other hip is flagged); a
        foot (the pelvis) absent leaves the tibia's (both femurs') long axis on a placeholder joint
        centre (:func:`~kinestream.estimator.init.initialise`), so that side's knee (both knees)
        flow but are flagged not observable (a constant offset is possible).
        """
        self._nan_cols = np.zeros(18, dtype=bool)
        self._doubtful_cols = np.zeros(18, dtype=bool)
        if self.known is not None:
            return
        for seg in absent:
            if seg.startswith(("thigh_", "shank_")):
                for joint in JOINTS:
                    if joint.side == seg[-1]:
                        self._nan_cols[joint_slice(joint)] = True
                    elif joint.name == "hip" and seg.startswith("thigh_"):
                        self._doubtful_cols[joint_slice(joint)] = True  # shared pelvis axis from one hip
            else:  # the pelvis: both femurs' hip centres; a foot: its tibia's ankle centre
                for joint in JOINTS:
                    if joint.name == "knee" and (seg == "pelvis" or joint.side == seg[-1]):
                        self._doubtful_cols[joint_slice(joint)] = True

    def _check_model_fit(self, bi: init.BodyInit) -> None:
        """Knees that did not move like hinges during the warm-up: their leg's joints are flagged not
        observable (the body model does not describe that data) and named in :attr:`model_fit`.

        The smoother's hinge and joint-centre factors then pull that leg's orientations (and through
        the hips the pelvis') toward a model the data violate. On the qmt full-body recording
        (relative rate ratio 0.69-0.71) its refined angles span ±180° (relative RMSE 20-120° against
        the angles of the file's own segment orientations), while the fused orientations with the
        warm-up's heading corrections stay within 4-16°. So that leg's joints (hip, knee, ankle) are
        computed from the fused orientations of its IMUs and the pelvis IMU, carried by the warm-up
        identification's heading corrections, with the identified anatomical frames, and its three
        IMUs get no smoother variables (as if absent), so they cannot drag the pelvis and the other
        leg (simulated shank on a loose strap: left knee flexion relative RMSE 118° -> 6°).
        """
        self.model_fit = {"knee_hinge_ratio": {}, "unfit": []}
        self._fused_cols = np.zeros(18, dtype=bool)
        self._unfit_segs = frozenset()
        for side in ("r", "l"):
            j = bi.joints.get(f"knee_{side}")
            if j is None or not math.isfinite(j.axis_ratio):
                continue
            self.model_fit["knee_hinge_ratio"][f"knee_{side}"] = round(float(j.axis_ratio), 3)
            if knee_fits(j):
                continue
            log.warning("knee_%s did not move like a hinge during the warm-up (relative rate ratio %.2f, "
                        "a hinge gives below %.2f): check that thigh_%s and shank_%s are the IMUs on that "
                        "thigh and shank and that both stream; the %s leg's angles are flagged not "
                        "observable",
                        side, j.axis_ratio, KNEE_HINGE_MAX_RATIO, side, side,
                        "right" if side == "r" else "left")
            self.model_fit["unfit"].append(f"knee_{side}")
            for joint in JOINTS:
                if joint.side == side:
                    self._doubtful_cols[joint_slice(joint)] = True
                    self._fused_cols[joint_slice(joint)] = True
            self._unfit_segs |= {f"thigh_{side}", f"shank_{side}", f"foot_{side}"}

    def _held_frames(self, bi: init.BodyInit, pelvis_up: np.ndarray) -> np.ndarray:
        """(9, 3, 3) anatomical frames (rows :data:`_FRAME_ROWS`) for the joints of legs that fail the
        model fit.

        As :meth:`_frames` from the identification ``bi`` (made with constant relative headings),
        except for such a leg: the identified knee axes assume the hinge the data
        violate (qmt full-body: 28-41° from the file's own segment axes, the joint-centre lines
        7-19°). The thigh frame keeps its long axis (joint-centre line) exactly and takes the thigh's
        knee axis only as the direction of x; the shank frame keeps its long axis and takes as x the
        thigh's x carried into the shank IMU at the mean relative orientation of the warm-up (one
        knee axis for both segments, so knee rotation is measured from the mean pose, not from the
        disagreement of two poorly determined axes); the ankle (its shank frame) and the foot frame
        follow that shank frame.
        """
        R_end = np.stack([bi.R[seg][-1] for seg in SEGMENTS])
        v, ax = bi.vectors, bi.axes
        M = self._frames(v, ax, pelvis_up, R_end, self._foot_M)
        for knee in self.model_fit["unfit"]:
            s = knee[-1]
            th, sh, ft = _SEG_INDEX[f"thigh_{s}"], _SEG_INDEX[f"shank_{s}"], _SEG_INDEX[f"foot_{s}"]
            M[th] = frames.frame_long_axis_master(ax[f"knee_{s}@thigh_{s}"],
                                                  v[f"thigh_{s}>hip_{s}"] - v[f"thigh_{s}>knee_{s}"])
            R_st = frames.mean_rotation(np.swapaxes(bi.R[f"shank_{s}"], 1, 2) @ bi.R[f"thigh_{s}"])
            M[sh] = frames.frame_long_axis_master(R_st @ M[th][:, 0],
                                                  v[f"shank_{s}>knee_{s}"] - v[f"shank_{s}>ankle_{s}"])
            M[_ANKLE_ROW[s]] = M[sh]
            M[ft] = frames.foot_frame(bi.R[f"shank_{s}"], M[_ANKLE_ROW[s]], bi.R[f"foot_{s}"],
                                      1.0 / self.rate_hz)
        return M

    def _publishable(self, t_s: float, angles: np.ndarray, std: np.ndarray, missing: tuple[str, ...],
                     stage: str) -> JointAngles:
        """A JointAngles record with the columns of missing / uncalibrated IMUs set to NaN."""
        nan = self._nan_cols.copy()
        for seg in missing:
            nan[COLUMNS_OF[seg]] = True
        if nan.any():
            angles = np.where(nan, np.nan, angles)
            std = np.where(nan, np.nan, std)
        obs = self._observable & ~self._doubtful_cols & ~nan & ~self._watch.cols
        return JointAngles(t_s, angles, std, obs, stage, self.state)

    # ----------------------------------------------------------------------------- donning / slip
    def recalibration_health(self) -> dict:
        """Health block of the mounting watch: counters, pending check, newest re-calibration."""
        return {"recalibrations": self.recalibrations, "last": self.last_recalibration,
                **self._watch.health()}

    def _recalibrate(self, step: GridStep, rc: Recalibration) -> list[JointAngles]:
        """Replace the statics of the IMUs in ``rc.changed`` by the re-identified ones and restart."""
        ro = self.opts.recal
        idf, changed, reason, cmp = rc.idf, rc.changed, rc.reason, rc.cmp
        names_v = [n for seg in changed for n in recal.SEGMENT_VECTORS[seg]]
        names_a = [n for seg in changed for n in recal.SEGMENT_AXES[seg] if n in self._statics.axes]
        log.warning("%s: mounting changed (%s, %s); re-calibrated from the last %.0f s of movement at %.1f s",
                    ", ".join(s for s in SEGMENTS if s in changed), reason, describe(cmp, changed),
                    ro.buffer_s, step.t_s)
        out = self._restart(step)  # the old window is emitted with the old statics
        st = self._statics
        for n in names_v:
            st.vectors[n] = np.asarray(idf.vectors[n], float).copy()
        for n in names_a:
            st.axes[n] = np.asarray(idf.axes[n], float).copy()
        if "pelvis" in changed:
            st.pelvis_up = np.asarray(idf.pelvis_up, float).copy()
            self._pelvis_recalibrated = True
        for seg in changed:
            if seg.startswith("foot") and seg in idf.foot_M:
                self._foot_M[seg] = idf.foot_M[seg].copy()
        # biases: while the sensors were off the body (or slipping) the smoother explained the broken
        # joint constraints partly by them; restart them as the warm-up does (gyro: the fusion's
        # estimate over the buffer; accelerometer: zero)
        for seg in (SEGMENTS if reason == "donning" else changed):
            i = _SEG_INDEX[seg]
            if idf.gyr_bias is not None:
                self._bias[i] = idf.gyr_bias[i]
            self._acc_bias[i] = 0.0
            st.gyr_bias[seg] = self._bias[i].copy()
            st.acc_bias[seg] = self._acc_bias[i].copy()
        # new heading corrections of the moved IMUs: the re-identification aligned them to the pelvis'
        # fused frame; the smoother's pelvis is D_pelvis times that
        D = _realigned(self._D_init, idf, changed)
        self._D_init = D
        self._D_live = D.copy()
        self._D_fused = _realigned(self._D_fused, idf, changed)
        self._R_last = D @ idf.R_fused_end  # (the pelvis axis sign cue of _update_M reads it)
        p = self._priors
        vs = dict(p.vector_sigma)
        axs = dict(p.axis_sigma)
        vs.update({n: ro.prior_vector_sigma_m for n in names_v})
        axs.update({n: ro.prior_axis_sigma_rad for n in names_a})
        self._priors = StaticPriors(dict(st.vectors), dict(st.axes), vs, axs, p.acc_bias_sigma)
        # the moved IMUs start from the re-identification's alignment (a few degrees off): looser
        # anchor priors than the others' (see _add_anchor)
        self._anchor_loose = frozenset(changed - {"pelvis"})
        self._update_M()
        if self.state == CalibrationState.CALIBRATED:
            self._calibrated_names = set(st.vectors) | set(st.axes)
        self._calibrated_names -= set(names_v) | set(names_a)
        self.state = CalibrationState.PROVISIONAL
        self._recalibrated = True
        self._stream_t0 = step.t_s
        if changed & {"pelvis", "thigh_r", "thigh_l"}:  # its window would mix two mountings
            triggers = self.drift.triggers
            self.drift = HipRotationAnchor(self.opts.hip_drift_window_s, self.opts.hip_drift_threshold_deg_s)
            self.drift.triggers = triggers
        self.recalibrations += 1
        self.last_recalibration = {
            "t_s": round(step.t_s, 3), "reason": reason, "segments": [s for s in SEGMENTS if s in changed],
            "angle_deg": {s: round(cmp.angle_deg[s], 2) for s in SEGMENTS if s in changed},
            "shift_m": {s: round(cmp.shift_m[s], 4) for s in SEGMENTS if s in changed}}
        self._watch.recalibrated(step.t_s, rc)
        return out

    def _update_M(self) -> None:
        st = self._statics
        self._M = self._frames(st.vectors, st.axes, st.pelvis_up, self._R_last, self._foot_M)
        self._watch.set_axes(st.axes, self._absent_at_start | self._unfit_segs)

    def _frames(self, vectors: dict, axes: dict, pelvis_up: np.ndarray, R_last: np.ndarray | None,
                foot_M: dict[str, np.ndarray]) -> np.ndarray:
        """(9, 3, 3) anatomical frames (rows :data:`_FRAME_ROWS`) from static vectors and axes, the
        pelvis up direction, the newest orientation estimates R_last (7, 3, 3, IMU→nav) and the foot
        frames."""
        right = None
        if "hip@pelvis" in axes and self._pelvis_right_from_hip_axis(vectors, axes):
            right = np.asarray(axes["hip@pelvis"], float)
            # its sign from the knee axes (which point right by the flexion cue) seen in the pelvis
            # frame at the newest orientation estimate: the hip axis' own sign is not reliable
            R = R_last
            if R is not None:
                cue = sum(R[0].T @ R[_SEG_INDEX[f"thigh_{s}"]] @ axes[f"knee_{s}@thigh_{s}"] for s in "rl"
                          if f"thigh_{s}" not in self._absent_at_start)
                if float(cue @ right) < 0:
                    right = -right
        M = frames.static_frames(vectors, axes, pelvis_up, pelvis_right=right)
        M.update(foot_M)
        for s in ("r", "l"):
            M[frames.ANKLE_SHANK[s]] = frames.ankle_shank(M, s)
        return np.stack([M[row] for row in _FRAME_ROWS])

    def _pelvis_right_from_hip_axis(self, vectors: dict, axes: dict) -> bool:
        """Whether the pelvis right axis must come from the shared hip flexion axis.

        Self-calibrated from ordinary walking, the hip centres are not identifiable (paper §2), so the
        hip axis is used, unless neither hip had a dominant rotation axis during the warm-up
        (:data:`init.HIP_AXIS_MAX_RATIO`): then that axis is not the flexion axis and the hip-centre line
        is the better estimate. A calibration whose pelvis IMU barely rotated says so (``pelvis_right``
        set); otherwise the hip-centre line is used unless it is far from the hip axis (the same rule
        as the offline solve).
        """
        if self.known is None:
            return self._hip_axis_defined
        if self._pelvis_recalibrated or getattr(self.known, "pelvis_right", None) is not None:
            return True
        line = np.asarray(vectors["pelvis>hip_r"], float) - np.asarray(vectors["pelvis>hip_l"], float)
        k = np.asarray(axes["hip@pelvis"], float)
        cos = abs(float(line @ k)) / max(float(np.linalg.norm(line) * np.linalg.norm(k)), 1e-12)
        return bool(np.degrees(np.arccos(min(cos, 1.0))) > PELVIS_LINE_TOL_DEG)

    # ----------------------------------------------------------------------------- streaming
    def _stream(self, step: GridStep) -> list[JointAngles]:
        out: list[JointAngles] = []
        idx = self._step_count
        if self.opts.recal.enabled and not self._warm_D and idx % self._watch.every == 0:
            due = self._watch.push(step)
            if due is not None:
                out += self._recalibrate(step, due)
        self._steps.append(step)
        self._step_count += 1
        if idx % self._spk == 0:
            out += self._keyframe(step, idx)
        if idx % self._live_every == 0:
            self._push_relw(step)
            a = self._angles(self._D_live[None], step.R_fused[None])[0]
            out.append(self._publishable(step.t_s, a, self._std_deg.copy(), step.missing, "live"))
        return out

    def _angles(self, D: np.ndarray, R_fused: np.ndarray) -> np.ndarray:
        """(N, 18) angles, degrees, of fused orientations R_fused (N, 7, 3, 3) under corrections D
        (N, 7, 3, 3); the joints of legs that fail the model fit under the warm-up's corrections."""
        a = angles_deg(D @ R_fused, self._M)
        if self._fused_cols.any():
            held = angles_deg(self._D_fused[None] @ R_fused, self._M_fused)
            a[:, self._fused_cols] = held[:, self._fused_cols]
        return a

    def _push_relw(self, step: GridStep) -> None:
        """Relative angular velocity of each joint (distal IMU frame), for the observability test."""
        w = step.gyr - step.gyr_bias
        if step.missing:
            w = np.where(np.isfinite(w), w, 0.0)  # placeholders: those joints are NaN anyway
        R = step.R_fused
        w_p_nav = R[_PROX] @ w[_PROX][:, :, None]
        self._relw.append(w[_DIST] - (np.swapaxes(R[_DIST], 1, 2) @ w_p_nav)[:, :, 0])  # w_D − R_Dᵀ R_P w_P
        keep = int(self.opts.observability_s * self.rate_hz / self._live_every)
        while len(self._relw) > keep:
            self._relw.popleft()

    def _observability(self) -> np.ndarray:
        obs = np.ones(18, dtype=bool)
        if self.state == CalibrationState.NONE or len(self._relw) < 10:
            return np.zeros(18, dtype=bool)
        W = np.stack(self._relw)  # (n, 6, 3)
        for j, joint in enumerate(JOINTS):
            if joint.name == "knee":
                continue
            s = np.linalg.svd(W[:, j], compute_uv=False)
            if s[0] <= 0 or s[1] / s[0] < self.opts.observability_ratio:
                sl = joint_slice(joint)
                obs[sl.start + 1] = False
                obs[sl.start + 2] = False
        return obs

    def _new_smoother(self) -> None:
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self.opts.relinearize_threshold)
        p.relinearizeSkip = self.opts.relinearize_skip
        p.findUnusedFactorSlots = True  # removed factors' slots are reused: the graph stays bounded
        self._smoother = gtsam.IncrementalFixedLagSmoother(self.opts.lag_s, p)

    def _static_keys(self) -> list[int]:
        keys = [K.vector(n) for n in K.VECTORS]
        keys += [K.axis(n) for n in used_axes(self.opts.model)]
        keys += [K.bias(s) for s in SEGMENTS]
        return keys

    def _keyframe(self, step: GridStep, idx: int) -> list[JointAngles]:
        out: list[JointAngles] = []
        self._k += 1
        k = self._k
        kf = _Keyframe(k, step.t_s, idx, step.R_fused.copy())
        block = self.opts.marginalize_every_s
        if self._kfs and block > 0 and step.t_s - self._kfs[-1].stamp < block:
            kf.stamp = self._kfs[-1].stamp
        else:
            kf.stamp = step.t_s
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        first = self._smoother is None or (k > 0 and not self._kfs)
        if self._smoother is None:
            self._new_smoother()
        # initial guess: previous correction applied to the fused orientation
        D = self._warm_D.get(id(step)) if self._warm_D else None
        if D is None:
            D = self._kfs[-1].D if self._kfs else self._D_init
        present = frozenset(SEGMENTS) - frozenset(step.missing) - self._unfit_segs
        kf.present = present
        entering = present - self._last_present
        R0 = np.stack([_project_so3(D[i] @ step.R_fused[i]) for i in range(_NSEG)])
        for seg in entering:
            self._align_heading(R0, seg, present)
        vecs = self._statics.vectors
        pos = chain_positions({s: R0[i][None] for i, s in enumerate(SEGMENTS)}, vecs)
        prev = self._kfs[-1] if self._kfs else None
        if prev is not None and k - 1 in self._pending_pos:
            p_prev, v_prev = self._pending_pos[k - 1]
            shift = p_prev[0] + v_prev[0] * (step.t_s - prev.t_s)
        else:
            shift = np.zeros(3)
            v_prev = np.zeros((_NSEG, 3))
        jointed = _jointed(present)
        for i, seg in enumerate(SEGMENTS):
            if seg not in present:
                continue
            values.insert(K.pose(seg, k), gtsam.Pose3(gtsam.Rot3(R0[i]), pos[seg][0] + shift))
            values.insert(K.vel(seg, k), np.asarray(v_prev[i] if seg not in entering else v_prev[0], float))
            keys = [K.pose(seg, k), K.vel(seg, k)]
            if seg in jointed:
                values.insert(K.angvel(seg, k), step.gyr[i] - self._bias[i])
                keys.append(K.angvel(seg, k))
            for key in keys:
                ts.insert((key, kf.stamp))
        if jointed:  # joint-centre, hinge and angular-velocity factors (see _jointed)
            add_keyframe_factors(graph, k, {s: step.gyr[i] for i, s in enumerate(SEGMENTS) if s in jointed},
                                 self.opts.model)
        # a segment whose parent has no data floats (only its relative angles matter): weak priors on
        # its velocity, heading and position keep its gauge conditioned, as the pelvis' is
        floating = [seg for seg in present - {"pelvis"} if _PARENT[seg][0] not in present]
        if "pelvis" in present and not {"thigh_r", "thigh_l"} & present:
            floating.append("pelvis")  # no joint ties it to a child either (as in _entry_priors)
        for seg in floating:
            graph.add(gtsam.PriorFactorVector(K.vel(seg, k), np.zeros(3),
                                              iso(3, self.opts.velocity_gauge_sigma)))
        self._pose_priors(graph, values, k, floating, tilt=1.0, heading=0.5,
                          position=self.opts.position_gauge_sigma)
        if self.opts.hip_drift:
            for side, sign in _HIP_SIGN.items():
                if self.drift.active(side) and {"pelvis", f"thigh_{side}"} <= present:
                    th = _SEG_INDEX[f"thigh_{side}"]
                    graph.add(hip_rotation_factor(
                        K.pose("pelvis", k), K.pose(f"thigh_{side}", k), self._M[0], self._M[th], sign,
                        math.radians(self.drift.target_deg[side]),
                        math.radians(self.opts.hip_drift_sigma_deg)))
                    self.drift_factors += 1
        # weak priors on the pelvis velocity and position: the common velocity and position of all
        # IMUs are gauges that only the anchor keyframe's priors fix; without them the window
        # becomes ill-conditioned after a while (see ``position_gauge_sigma``); a floating pelvis
        # has them already
        if "pelvis" in present and "pelvis" not in floating:
            graph.add(gtsam.PriorFactorVector(K.vel("pelvis", k), np.zeros(3),
                                              iso(3, self.opts.velocity_gauge_sigma)))
            graph.add(gtsam.PoseTranslationPrior3D(K.pose("pelvis", k), pos["pelvis"][0] + shift,
                                                   iso(3, self.opts.position_gauge_sigma)))
        if first:
            self._add_anchor(graph, values, k, v_prev, present, entering)
        else:
            self._add_imu_factors(graph, prev, idx, k)
            self._entry_priors(graph, values, k, entering, present)
        self._last_present = present
        for key in self._static_keys():
            ts.insert((key, step.t_s))
        # keyframes about to leave the window: read their final estimate and refine their steps
        horizon = step.t_s - self.opts.lag_s
        while self._kfs and self._kfs[0].stamp < horizon:
            old = self._kfs.popleft()
            self._read_estimate(old)
            out += self._refine_up_to(old)
        try:
            self._smoother.update(graph, values, ts)
            for _ in range(self.opts.extra_iterations):
                self._smoother.update()
            self.updates += 1
        except (RuntimeError, ValueError) as exc:
            self.failures += 1
            text = " ".join(str(exc).split())
            log.warning("smoother update failed at %.2f s (%s); re-anchoring", step.t_s,
                        text[:text.find("Thrown")].strip() if "Thrown" in text else text[:200])
            self._kfs.append(kf)
            kf.D = D.copy()
            out += self._restart(step)
            return out
        self._kfs.append(kf)
        self._read_estimate(kf)
        self._D_live = kf.D
        self._R_last = kf.D @ kf.R_fused
        if step.t_s - self._last_quality_t >= self.opts.quality_every_s:
            self._last_quality_t = step.t_s
            self._quality(kf)
            self._observable = self._observability()
            self._refresh_statics()
            if (self.state == CalibrationState.PROVISIONAL and (self.known is None or self._recalibrated)
                    and step.t_s - self._stream_t0 >= self.opts.converge_s):
                self.state = CalibrationState.CALIBRATED
                self._calibrated_names = set()
                log.info("self-calibration converged at %.1f s", step.t_s)
        return out

    def _add_imu_factors(self, graph, prev: _Keyframe, idx: int, k: int) -> None:
        """Preintegration factors from ``prev`` to keyframe ``k``, for the IMUs with data throughout."""
        steps = [s for s in self._steps]  # includes prev keyframe step .. current step
        i0 = len(steps) - 1 - (idx - prev.step_index)
        seg_steps = steps[i0:]
        tt = np.array([s.t_s for s in seg_steps])
        acc = np.stack([s.acc for s in seg_steps])  # (n, 7, 3)
        gyr = np.stack([s.gyr for s in seg_steps])
        gaps = {seg for s in seg_steps for seg in s.missing}
        for i, seg in enumerate(SEGMENTS):
            if seg in gaps or seg not in prev.present:
                continue
            b = gtsam.imuBias.ConstantBias(self._acc_bias[i], self._bias[i])
            add_imu_factor(graph, seg, prev.k, preintegrate(self._pparams, tt, acc[:, i], gyr[:, i], 0,
                                                            len(tt) - 1, b))

    def _align_heading(self, R0: np.ndarray, seg: str, present: frozenset[str]) -> None:
        """Initial guess of a segment whose data return: turn it about nav z so that its hinge axis
        agrees with its parent's (the pelvis: with a thigh's) in the horizontal plane (its fused
        heading did not follow the segment while it was silent)."""
        if seg == "pelvis":  # the pelvis to a thigh with data (the hip axes)
            child = next((c for c in ("thigh_r", "thigh_l") if c in present), None)
            if child is None:
                return
            ref, a_ref, a_own = child, _PARENT[child][2], _PARENT[child][1]
        elif _PARENT[seg][0] in present:
            ref, a_ref, a_own = _PARENT[seg]
        else:
            return
        axes = self._statics.axes
        if a_ref not in axes or a_own not in axes:
            return
        u = R0[_SEG_INDEX[ref]] @ np.asarray(axes[a_ref], float)
        v = R0[_SEG_INDEX[seg]] @ np.asarray(axes[a_own], float)
        if math.hypot(u[0], u[1]) < 0.3 or math.hypot(v[0], v[1]) < 0.3:
            return  # axis near vertical: its heading says nothing
        psi = math.atan2(v[0] * u[1] - v[1] * u[0], v[0] * u[0] + v[1] * u[1])
        c, sn = math.cos(psi), math.sin(psi)
        R0[_SEG_INDEX[seg]] = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]]) @ R0[_SEG_INDEX[seg]]

    def _entry_priors(self, graph, values, k: int, entering, present) -> None:
        """Priors that determine a segment at the keyframe its data return (no preintegration factor
        reaches it yet): loose pose and velocity around the initial guess; a floating segment (its
        parent without data) gets its heading and position pinned, being a gauge."""
        o = self.opts
        for seg in entering:
            if seg == "pelvis":
                floating = not {"thigh_r", "thigh_l"} & present
            else:
                floating = _PARENT[seg][0] not in present
            self._pose_priors(graph, values, k, [seg], tilt=o.entry_tilt_sigma,
                              heading=o.pose_prior_heading_sigma if floating else o.entry_heading_sigma,
                              position=o.pose_prior_position_sigma if floating else o.entry_position_sigma,
                              pelvis_gauge=False)
            graph.add(gtsam.PriorFactorVector(K.vel(seg, k), values.atVector(K.vel(seg, k)),
                                              iso(3, o.entry_velocity_sigma)))

    def _add_anchor(self, graph, values, k, v0, present, entering) -> None:
        """Statics, biases and priors of a (re)started smoother at keyframe ``k``."""
        o = self.opts
        st = self._statics
        for n, v in st.vectors.items():
            values.insert(K.vector(n), np.asarray(v, float))
        for n in used_axes(o.model):
            values.insert(K.axis(n), gtsam.Unit3(np.asarray(st.axes[n], float)))
        for i, seg in enumerate(SEGMENTS):
            values.insert(K.bias(seg), gtsam.imuBias.ConstantBias(self._acc_bias[i], self._bias[i]))
        data = WindowData(np.zeros(1), {}, {}, {s: self._bias[i] for i, s in enumerate(SEGMENTS)},
                          {s: self._acc_bias[i] for i, s in enumerate(SEGMENTS)})
        add_static_factors(graph, self._priors, data, o.model)
        # every IMU pose and velocity of the anchor keyframe gets a prior: with one keyframe and no
        # IMU factor yet, tilt and velocity of the distal IMUs are not determined by anything else
        # every IMU pose and velocity of the anchor keyframe gets a prior (segments whose data just
        # returned: the loose entry priors)
        known = [seg for seg in SEGMENTS if seg in present and seg not in entering]
        if k == 0 and "pelvis" in known:
            add_gauge(graph, values.atPose3(K.pose("pelvis", k)), o.model)
            known.remove("pelvis")
        loose = [seg for seg in known if seg in self._anchor_loose]
        known = [seg for seg in known if seg not in self._anchor_loose]
        self._anchor_loose = frozenset()
        self._pose_priors(graph, values, k, known, o.pose_prior_tilt_sigma, o.pose_prior_heading_sigma,
                          o.pose_prior_position_sigma)
        ro = o.recal
        self._pose_priors(graph, values, k, loose, ro.anchor_tilt_sigma_rad, ro.anchor_heading_sigma_rad,
                          o.entry_position_sigma, pelvis_gauge=False)
        known += loose
        for seg in known:
            i = _SEG_INDEX[seg]
            graph.add(gtsam.PriorFactorVector(K.vel(seg, k), np.asarray(v0[i], float),
                                              iso(3, o.velocity_prior_sigma if k else 1.0)))
        self._entry_priors(graph, values, k, entering, present)

    def _pose_priors(self, graph, values, k, segs, tilt: float, heading: float, position: float,
                     pelvis_gauge: bool = True) -> None:
        """Pose priors at the current estimate: the pelvis with the gauge noise (``pelvis_gauge``),
        others with the given tilt / heading (nav frame, rad) and position (m) sigmas."""
        from kinestream.estimator.noise import pelvis_gauge_noise

        nz = self.opts.model.noise
        for seg in segs:
            pose = values.atPose3(K.pose(seg, k))
            if seg == "pelvis" and pelvis_gauge:
                noise = pelvis_gauge_noise(nz, pose.rotation().matrix())
            else:
                R = pose.rotation().matrix()
                cov = np.zeros((6, 6))
                cov[:3, :3] = R.T @ np.diag([tilt ** 2] * 2 + [heading ** 2]) @ R
                cov[3:, 3:] = np.eye(3) * position ** 2
                noise = gtsam.noiseModel.Gaussian.Covariance(cov)
            graph.add(gtsam.PriorFactorPose3(K.pose(seg, k), pose, noise))

    def _restart(self, step: GridStep) -> list[JointAngles]:
        """Re-anchor: a fresh smoother whose first keyframe is the next one (see module docstring)."""
        self.restarts += 1
        self._refresh_statics()
        st = self._statics
        nz = self.opts.model.noise
        if self.state == CalibrationState.PROVISIONAL:
            vsig = {n: nz.vector_prior_sigma * 0.5 for n in st.vectors}
            asig = {n: nz.axis_prior_sigma * 0.5 for n in st.axes}
        else:
            vsig = {n: nz.vector_prior_sigma_calibrated for n in st.vectors}
            asig = {n: held_axis_sigma(n, nz) for n in st.axes}
        if self.state == CalibrationState.PROVISIONAL and self._calibrated_names:
            # after a re-calibration only the re-identified statics are provisional
            cal = self._calibrated_names
            vsig.update({n: nz.vector_prior_sigma_calibrated for n in st.vectors if n in cal})
            asig.update({n: held_axis_sigma(n, nz) for n in st.axes if n in cal})
        self._priors = StaticPriors(dict(st.vectors), dict(st.axes), vsig, asig, self._priors.acc_bias_sigma)
        # emit everything up to the newest keyframe as refined: the old window ends here
        out_kfs = list(self._kfs)
        out: list[JointAngles] = []
        for kf in out_kfs:
            out += self._refine_up_to(kf)
        self._kfs.clear()
        self._new_smoother()
        if out_kfs:
            self._D_init = out_kfs[-1].D
        return out

    def _read_estimate(self, kf: _Keyframe) -> None:
        """Corrections, positions and velocities of keyframe ``kf`` from the smoother; a segment
        without variables there keeps its newest correction and takes the pelvis' motion."""
        try:
            D = self._D_live.copy()
            pos = np.zeros((_NSEG, 3))
            vel = np.zeros((_NSEG, 3))
            ref = None
            for i, seg in enumerate(SEGMENTS):
                if seg not in kf.present:
                    continue
                pose = self._smoother.calculateEstimatePose3(K.pose(seg, kf.k))
                D[i] = pose.rotation().matrix() @ kf.R_fused[i].T
                pos[i] = pose.translation()
                vel[i] = self._smoother.calculateEstimateVector(K.vel(seg, kf.k))
                ref = i if ref is None else ref
            for i, seg in enumerate(SEGMENTS):
                if seg not in kf.present and ref is not None:
                    pos[i], vel[i] = pos[ref], vel[ref]
        except RuntimeError:
            return
        kf.D = D
        self._pending_pos[kf.k] = (pos, vel)
        for key in [key for key in self._pending_pos if key < kf.k - 2]:
            del self._pending_pos[key]

    def _refresh_statics(self) -> None:
        sm = self._smoother
        if sm is None:
            return
        st = self._statics
        try:
            est = sm.calculateEstimate()
            vecs = {n: np.array(est.atPoint3(K.vector(n))) for n in K.VECTORS}
            axes = {n: np.array(est.atUnit3(K.axis(n)).point3()) for n in used_axes(self.opts.model)}
            for i, seg in enumerate(SEGMENTS):
                b = est.atConstantBias(K.bias(seg))
                self._bias[i] = b.gyroscope()
                self._acc_bias[i] = b.accelerometer()
        except RuntimeError:
            return
        st.vectors.update(vecs)
        st.axes.update(axes)
        st.gyr_bias.update({s: self._bias[i].copy() for i, s in enumerate(SEGMENTS)})
        st.acc_bias.update({s: self._acc_bias[i].copy() for i, s in enumerate(SEGMENTS)})
        old = self._M
        self._update_M()
        self._carry_feet(old)

    def _carry_feet(self, old: np.ndarray | None) -> None:
        """Turn each foot frame with its ankle's shank frame, from the frames ``old`` (rows
        :data:`_FRAME_ROWS`) to the current ones.

        A foot frame is the ankle's shank frame carried to the foot IMU at the warm-up's mean pose
        (:func:`frames.foot_frame`). As the smoother refines the ankle axis in the shank IMU, the foot
        frame follows, as the offline solve's follows each window's: held, the ankle rotation offset
        drifted with the axis (a simulated 10-minute home walk, self-calibrated: by +3.1° right and
        -1.1° left). Not after a re-calibration: a remounted shank IMU leaves the foot IMU's frame
        where it was.
        """
        if old is None or not self._foot_M:
            return
        for s in ("r", "l"):
            foot = f"foot_{s}"
            if foot in self._foot_M:
                a = _ANKLE_ROW[s]
                self._foot_M[foot] = _project_so3(self._foot_M[foot] @ old[a].T @ self._M[a])
                self._M[_SEG_INDEX[foot]] = self._foot_M[foot]

    def _quality(self, kf: _Keyframe) -> None:
        """Marginal std of the 18 angles at keyframe ``kf`` (joint marginals of the IMU rotations)."""
        sm = self._smoother
        try:
            segs = [s for s in SEGMENTS if s in kf.present]
            keys = [K.pose(s, kf.k) for s in segs]
            order = gtsam.Ordering()
            for key in keys:
                order.push_back(key)
            # the joint marginal information of these poses, by eliminating every other variable of the
            # window linearised at the estimate (what gtsam.Marginals does, without the Bayes-tree
            # shortcuts it needs to join separate cliques), inverted
            lin = sm.getFactors().linearize(sm.calculateEstimate())
            info, _ = lin.marginal(keys).hessian(order)
            cov = np.linalg.inv(info)
            col = {_SEG_INDEX[s]: n for n, s in enumerate(segs)}
        except (RuntimeError, np.linalg.LinAlgError) as exc:
            log.debug("marginals failed: %s", exc)
            self._std_deg = np.full(18, np.nan)
            return
        R = np.stack([_project_so3(kf.D[i] @ kf.R_fused[i]) for i in range(_NSEG)])
        std = np.full(18, np.nan)
        a = angles_deg(R[None], self._M)[0]
        for j, joint in enumerate(JOINTS):
            p, d = _PROX[j], _DIST[j]
            if p not in col or d not in col:
                continue
            rel = R[p].T @ R[d]  # IMU_D -> IMU_P
            # δrel (distal IMU frame) = δD - rel^T δP; into the distal anatomical frame with M_D^T
            J = np.zeros((3, 12))
            J[:, 0:3] = -rel.T
            J[:, 6:9] = np.eye(3)
            sel = np.r_[6 * col[p]: 6 * col[p] + 6, 6 * col[d]: 6 * col[d] + 6]
            C = cov[np.ix_(sel, sel)]
            C_rel = J @ C @ J.T
            Md = self._M[d]
            C_anat = Md.T @ C_rel @ Md
            abc = np.radians(a[joint_slice(joint)]) * _SIGNS[j]
            E = _euler_rate_inverse(abc)
            C_abc = E @ C_anat @ E.T
            std[joint_slice(joint)] = np.degrees(np.sqrt(np.clip(np.diag(C_abc), 0.0, None)))
        self._std_deg = std

    # ----------------------------------------------------------------------------- refined output
    def _refine_up_to(self, kf: _Keyframe) -> list[JointAngles]:
        """Refined angles of the grid steps from the previous refined keyframe up to ``kf``."""
        prev = self._last_refined_kf
        if kf.D is None:
            kf.D = prev.D.copy() if prev is not None else self._D_init.copy()
        steps = []
        while self._steps and self._steps[0].t_s < kf.t_s:
            steps.append(self._steps.popleft())
        self._last_refined_kf = kf
        if self.opts.hip_drift and kf.D is not None and self._M is not None:
            R = kf.D @ kf.R_fused
            self.drift.push(kf.t_s, {side: math.degrees(hip_rotation_rad(
                R[0], R[_SEG_INDEX[f"thigh_{side}"]], self._M[0], self._M[_SEG_INDEX[f"thigh_{side}"]], sgn))
                for side, sgn in _HIP_SIGN.items()})
        if not steps:
            return []
        if prev is None:
            return self._refined_angles(steps, kf.D, kf.D, kf.t_s, kf.t_s)
        return self._refined_angles(steps, prev.D, kf.D, prev.t_s, kf.t_s)

    def _refined_angles(self, steps, D_a, D_b, t_a, t_b) -> list[JointAngles]:
        t = np.array([s.t_s for s in steps])
        D = _rel_correction(D_a, D_b, t_a, t_b, t)
        a = self._angles(D, np.stack([s.R_fused for s in steps]))
        return [self._publishable(float(t[i]), a[i], self._std_deg.copy(), steps[i].missing, "refined")
                for i in range(len(steps))]


def statics_from_doc(doc: dict) -> tuple[Statics, dict[str, np.ndarray] | None, CalibrationState]:
    """Inverse of :meth:`StreamingEstimator.statics_doc` (raises KeyError/ValueError on bad input)."""
    st = Statics({k: np.asarray(v, float) for k, v in doc["vectors_m"].items()},
                 {k: np.asarray(v, float) for k, v in doc["axes"].items()},
                 np.asarray(doc["pelvis_up"], float),
                 {k: np.asarray(v, float) for k, v in doc.get("gyr_bias_rad_s", {}).items()},
                 {k: np.asarray(v, float) for k, v in doc.get("acc_bias_m_s2", {}).items()})
    foot = {k: np.asarray(v, float) for k, v in doc.get("foot_frames", {}).items()} or None
    if set(st.vectors) != set(K.VECTORS):
        raise ValueError("vectors_m must name the 12 IMU→joint vectors")
    return st, foot, CalibrationState(doc.get("state", "calibrated"))


__all__ = ["GridStep", "StreamingEstimator", "StreamingOptions", "angles_deg", "statics_from_doc"]
