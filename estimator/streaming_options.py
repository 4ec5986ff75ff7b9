"""Settings of the streaming estimator (:class:`~kinestream.estimator.streaming.StreamingEstimator`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from kinestream.estimator import recalibration as recal
from kinestream.estimator.bodymodel import ModelOptions


@dataclass(frozen=True)
class StreamingOptions:
    """Settings of the streaming estimator (times in s on the output time base).

    Attributes:
        keyframe_rate_hz: keyframes per second; the grid steps per keyframe are set from the
            measured grid rate at the end of the warm-up (200 Hz: 40 steps, 100 Hz: 20). With
            ``lag_s`` 4 s at 5 keyframes/s the window holds as many keyframes as 2 s at 10/s (same
            cost) but spans twice the time, and the pelvis-thigh relative heading is better
            determined (calibrated s01-treadmill refined hip adduction 2.01 -> 1.83 deg, its
            difference to the offline solve 1.71 -> 1.17 deg; the solve uses 5 keyframes/s too).
        live_rate_hz: live outputs per second (every n-th grid step, n from the grid rate).
        lag_s: fixed-lag window; refined angles leave it between about ``lag_s -
            marginalize_every_s`` and ``lag_s`` plus one keyframe interval after their time (a block
            leaves once its first keyframe is older than ``lag_s``; the checks run at keyframes).
        marginalize_every_s: keyframes are marginalised in blocks of this length (their keys share
            one timestamp): with iSAM2 a marginalisation re-eliminates the whole window (the oldest
            keyframe sits at the far end of the chain), so it is done once per block, not per keyframe.
        init_s: warm-up buffer when vectors and axes are known (heading alignment and the batch
            refinement of the relative headings). The longer, the better the headings the stream
            starts from and keeps (the hip-rotation anchor holds their level): calibrated, refined
            hip adduction 5 s -> 15 s: s01-treadmill 1.53 -> 1.48, s02-treadmill 1.92 -> 1.78,
            s01-home 0.92 -> 0.80 deg (30 s: 1.43 / 1.78 / 0.79, but ankle dorsiflexion +0.05 and
            s02 hip flexion +0.12).
        init_unrefined_s: with known statics and no batch refinement (``warmup_refine`` off, an IMU
            absent, a knee that fails the model fit), the heading alignment uses only the buffer's
            last this many seconds (:func:`~kinestream.estimator.warmup.aligned_on_tail`).
        selfcal_s: warm-up buffer for a self-calibration (batch identification of vectors and axes).
            A longer one is less likely to place a knee centre centimetres along its axis (see
            docs/accuracy.md): refined, simulated 10-minute home walk (seed 11) 30 s -> 45 s:
            0.79/0.79/0.84/0.52/0.58 -> 0.30/0.59/0.78/0.35/0.57 deg hip flexion/adduction/rotation/
            knee/ankle (seed 12 and the shared recordings within 0.05).
        min_motion_s: the warm-up also needs this much movement (a leg IMU turning faster than
            ``motion_rate_rad_s``): headings and joint vectors are not observable while standing.
        motion_rate_rad_s: rate threshold of "movement", rad/s.
        max_warmup_s: the warm-up buffer slides beyond this length while the subject keeps still.
        warmup_refine: refine the warm-up's identification by the offline solve's batch LM over the
            warm-up buffer (:func:`~kinestream.estimator.solve.solve_window`: the same factors, all
            keyframes at once) before streaming from it. The algebraic identification alone left
            relative headings 10-15 deg off on s02 and self-calibrated vectors the fixed-lag window
            corrects only slowly (measured, relative RMSE hip flexion / adduction / rotation, before
            -> after: calibrated s02-treadmill 2.02/4.59/3.50 -> 1.21/2.28/1.53, self-calibrated
            s01-treadmill 3.22/5.15/5.10 -> 1.54/2.08/1.23). Skipped when an IMU is absent or a knee
            fails the model fit (the solve needs all seven, on a model they fit).
        warmup_refine_wait: the refinement runs on a background thread; streaming starts this many
            warm-up lengths of data after the buffer ended, waiting for the thread only if it is not
            done by then (a replay at full speed always waits there, so results do not depend on the
            machine's speed; live, the thread has that long: 5 s buffer 1.4-6.6 s of CPU, 30 s buffer
            37-48 s on a 2-core machine shared with two other heavy jobs, less on a quiet one). The
            steps that arrived meanwhile are caught up.
        realtime: the steps arrive in real time (live ports, a paced replay): after the warm-up the
            buffered steps are then caught up ``catchup_steps`` per incoming step (bounded work per
            step: a watchdog or the serial queues never see one long stall); otherwise (a replay as
            fast as possible, offline use) at once. A property of the run, not of the machine, so
            replays give the same records however loaded the machine is.
        catchup_steps: grid steps processed per incoming step while catching up in real time.
        hip_drift: run the streaming hip I/E drift mechanism
            (:class:`~kinestream.estimator.hip_rotation.HipRotationAnchor` + soft factor).
        hip_drift_window_s / hip_drift_threshold_deg_s: window (s) and slope threshold (deg/s, the
            offline solve's value) of the residual-drift monitor reported in health.
        hip_drift_sigma_deg: sigma of the soft hip-rotation prior on every keyframe, deg.
        converge_s: streaming time after which a self-calibration counts as ``calibrated``.
        relinearize_threshold: iSAM2 relinearisation threshold (tangent-space units).
        relinearize_skip: iSAM2 relinearisation check every this many updates.
        extra_iterations: additional iSAM2 updates (no new factors) per keyframe.
        quality_every_s: period of the marginal-covariance computation.
        observability_s: window of the observability test.
        observability_ratio: second/first singular value below which a hip/ankle is called 1-DOF.
        pose_prior_tilt_sigma / pose_prior_heading_sigma: re-anchor priors on IMU rotations, rad.
        pose_prior_position_sigma: re-anchor prior on IMU positions, m.
        velocity_prior_sigma: re-anchor prior on IMU velocities, m/s.
        velocity_gauge_sigma: per-keyframe zero-mean prior on the pelvis velocity, m/s (weak; keeps
            the common-velocity gauge conditioned over a long run).
        position_gauge_sigma: per-keyframe prior on the pelvis position at its predicted value, m
            (weak). The body's absolute position is a gauge: without it only the anchor keyframe
            fixes it, its variance grows with the cube of the time since, and after ~40 s of a 2 s
            window iSAM2's Cholesky factorisation fails ("indeterminate system"; measured on every
            recording, the period shrinking with a longer lag).
        entry_tilt_sigma / entry_heading_sigma (rad), entry_position_sigma (m),
        entry_velocity_sigma (m/s): priors on a segment at the keyframe its data return (or first
            arrive), around the initial guess; the joint factors and the following preintegration
            factors then place it.
        model: graph structure and noise (shared with the offline solve).
        recal: donning / doffing / slip detection and re-calibration
            (:class:`~kinestream.estimator.recalibration.RecalibrationOptions`).
    """

    keyframe_rate_hz: float = 5.0
    lag_s: float = 4.0
    marginalize_every_s: float = 2.0
    init_s: float = 15.0
    init_unrefined_s: float = 5.0
    selfcal_s: float = 45.0
    min_motion_s: float = 3.0
    motion_rate_rad_s: float = 1.0
    max_warmup_s: float = 120.0
    warmup_refine: bool = True
    warmup_refine_wait: float = 1.0
    realtime: bool = False
    catchup_steps: int = 4
    converge_s: float = 120.0
    hip_drift: bool = True
    hip_drift_window_s: float = 30.0
    hip_drift_threshold_deg_s: float = 0.05
    hip_drift_sigma_deg: float = 8.0
    live_rate_hz: float = 100.0
    relinearize_threshold: float = 0.2
    relinearize_skip: int = 10
    extra_iterations: int = 0
    quality_every_s: float = 5.0
    observability_s: float = 2.0
    observability_ratio: float = 0.25
    pose_prior_tilt_sigma: float = 0.02
    pose_prior_heading_sigma: float = 0.02
    pose_prior_position_sigma: float = 0.02
    velocity_prior_sigma: float = 0.3
    velocity_gauge_sigma: float = 2.0
    position_gauge_sigma: float = 1.0
    entry_tilt_sigma: float = 0.1
    entry_heading_sigma: float = 0.5
    entry_position_sigma: float = 0.1
    entry_velocity_sigma: float = 1.0
    model: ModelOptions = field(default_factory=ModelOptions)
    recal: recal.RecalibrationOptions = field(default_factory=recal.RecalibrationOptions)

    def __post_init__(self) -> None:
        if not self.lag_s >= self.marginalize_every_s > 0:
            raise ValueError(f"lag {self.lag_s} s: the fixed-lag window must be at least one marginalisation "
                             f"block ({self.marginalize_every_s} s) long, or keyframes leave it before they "
                             f"are estimated; use a lag of {self.marginalize_every_s} s or more")
