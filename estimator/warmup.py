"""The streaming estimator's warm-up: the buffered grid steps as arrays and their identification.

The warm-up buffer (:class:`~kinestream.records.GridStep` s, seconds of data) becomes
:class:`WarmupData`; :func:`identify_warmup` aligns the IMU headings and, without known statics,
identifies the IMU→joint vectors and hinge axes (:func:`kinestream.estimator.init.initialise`), then
refines both by the offline solve's batch LM over the same buffer
(:func:`~kinestream.estimator.solve.solve_window`). It reads only its arguments, so it can run on a
background thread while the stream buffers (:class:`WarmupJob`).
"""

from __future__ import annotations

import concurrent.futures
import logging
import time
from dataclasses import dataclass, replace

import numpy as np

from kinestream.conventions import SEGMENTS
from kinestream.estimator import init
from kinestream.estimator import keys as K
from kinestream.estimator.bodymodel import WindowData
from kinestream.estimator.noise import NoiseParams
from kinestream.estimator.solve import SolveOptions, Statics, priors_from_statics, solve_window
from kinestream.estimator.streaming_options import StreamingOptions
from kinestream.records import GridStep

log = logging.getLogger(__name__)

#: Fraction of the warm-up a segment may miss and still be identified (its gaps are bridged).
WARMUP_MISSING_MAX = 0.1


#: A knee whose relative angular velocity (distal IMU frame, over the warm-up) has a second singular
#: value above this fraction of the first does not move like a hinge. Measured over the 30 s
#: self-calibration warm-up: 0.12-0.20 on the simulated treadmill and home walks (soft-tissue motion
#: included); 0.69-0.71 on the qmt full-body recording, whose knees fail an orientation-free hinge
#: test as badly as a left thigh paired with a right shank.
KNEE_HINGE_MAX_RATIO = 0.4


def held_axis_sigma(name: str, nz: NoiseParams) -> float:
    """Prior sigma (rad) of a calibrated, or batch-refined, hinge axis in the smoother.

    The knee axes get the looser ``axis_prior_sigma_calibrated``: the gait takes them toward its
    functional axis, and starting there keeps the thigh frames and the hip adduction offsets from
    drifting over the first minute (see :func:`identify_warmup`). The ankle
    axes are the x axes of the ankles' shank frames and the ankle angles turn with their errors;
    they keep the solve's ``axis_prior_sigma_hinge_calibrated`` (simulated subject 204, seed 1204:
    ankle dorsiflexion 1.24 with the looser prior against 0.68 in the offline solve).
    """
    ankle = K.AXES[name][1].startswith("ankle")
    return nz.axis_prior_sigma_hinge_calibrated if ankle else nz.axis_prior_sigma_calibrated


def knee_fits(j: init.JointInit | None) -> bool:
    """Whether a knee moved like a hinge over the warm-up (:data:`KNEE_HINGE_MAX_RATIO`); a knee
    without a finite ratio (not identified) counts as fitting."""
    return j is None or not j.axis_ratio > KNEE_HINGE_MAX_RATIO


@dataclass(frozen=True)
class WarmupData:
    """The warm-up buffer as arrays (SEGMENTS keys): times (s), specific force (m/s²), raw and
    bias-corrected rates (rad/s), fused orientations (IMU→nav), median fusion gyro bias (rad/s),
    the IMUs absent from it and the grid rate (Hz). Gaps of present IMUs are bridged."""

    t: np.ndarray
    acc: dict[str, np.ndarray]
    gyr: dict[str, np.ndarray]
    gyr_c: dict[str, np.ndarray]
    Rf: dict[str, np.ndarray]
    bias: dict[str, np.ndarray]
    absent: frozenset[str]
    rate: float


def warmup_data(warm: list[GridStep]) -> WarmupData:
    """The buffered grid steps as arrays; an IMU missing from more than :data:`WARMUP_MISSING_MAX` of
    them is absent, the gaps of the others are bridged."""
    t = np.array([s.t_s for s in warm])
    have = {seg: np.array([seg not in s.missing for s in warm]) for seg in SEGMENTS}
    absent = frozenset(seg for seg in SEGMENTS if have[seg].mean() < 1.0 - WARMUP_MISSING_MAX)
    acc = {seg: bridge(t, np.stack([s.acc[i] for s in warm]), have[seg]) for i, seg in enumerate(SEGMENTS)}
    gyr = {seg: bridge(t, np.stack([s.gyr[i] for s in warm]), have[seg]) for i, seg in enumerate(SEGMENTS)}
    Rf = {seg: np.stack([s.R_fused[i] for s in warm]) for i, seg in enumerate(SEGMENTS)}
    b_all = np.stack([s.gyr_bias for s in warm])  # (N, 7, 3)
    bias = {seg: np.zeros(3) if seg in absent else np.median(b_all[have[seg], i], axis=0)
            for i, seg in enumerate(SEGMENTS)}
    gyr_c = {seg: gyr[seg] - bias[seg] for seg in SEGMENTS}
    return WarmupData(t, acc, gyr, gyr_c, Rf, bias, absent, 1.0 / float(np.median(np.diff(t))))


def warmup_slice(data: WarmupData, n0: int) -> WarmupData:
    """The warm-up arrays from step ``n0`` on."""
    def cut(d: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {k: v[n0:] for k, v in d.items()}

    return replace(data, t=data.t[n0:], acc=cut(data.acc), gyr=cut(data.gyr), gyr_c=cut(data.gyr_c),
                   Rf=cut(data.Rf))


@dataclass(frozen=True)
class WarmupFit:
    """Result of the warm-up identification.

    Attributes:
        algebraic: the algebraic identification (:func:`~kinestream.estimator.init.initialise`) of the
            warm-up steps from ``first`` on.
        refined: the batch LM refinement of it; ``algebraic`` itself when no refinement ran.
        gyr_bias / acc_bias: the refinement's static IMU biases (SEGMENTS keys; rad/s, m/s²), empty
            without one.
        cpu_s: CPU time of both, s.
    """

    algebraic: init.BodyInit
    refined: init.BodyInit
    gyr_bias: dict[str, np.ndarray]
    acc_bias: dict[str, np.ndarray]
    cpu_s: float
    first: int = 0  #: index of the first warm-up step the fit covers (earlier steps give no angles)

    @property
    def by_batch(self) -> bool:
        """Whether the batch LM refined the identification."""
        return self.refined is not self.algebraic


@dataclass
class WarmupJob:
    """A warm-up identification running on a background thread; streaming starts at ``start_t_s``."""

    warm: list[GridStep]
    data: WarmupData
    future: concurrent.futures.Future
    start_t_s: float


def bridge(t: np.ndarray, x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(N, 3) samples with the rows where ``valid`` is False interpolated from the valid ones."""
    if valid.all() or not valid.any():
        return x
    out = x.copy()
    for c in range(x.shape[1]):
        out[~valid, c] = np.interp(t[~valid], t[valid], x[valid, c])
    return out


def steps_per_keyframe(rate_hz: float, keyframe_rate_hz: float) -> int:
    """Grid steps per keyframe at the grid rate ``rate_hz`` (200 Hz, 5 keyframes/s: 40)."""
    return max(1, int(round(rate_hz / keyframe_rate_hz)))


def carried_axes(known: Statics | None) -> dict[str, np.ndarray] | None:
    """Axes of the known statics that the warm-up keeps: as in the offline solve, hip axes come
    from the data (the axis a multi-DOF calibration task finds is not the gait flexion axis);
    knee and ankle axes carry over from the calibration. None without known statics."""
    if known is None:
        return None
    return {n: a for n, a in known.axes.items() if not n.startswith("hip")}


def identify_warmup(data: WarmupData, opts: StreamingOptions, known: Statics | None) -> WarmupFit:
    """Heading alignment and (self-calibration, ``known`` None) identification of the warm-up
    buffer, then the batch LM refinement (``opts.warmup_refine``) when every IMU streamed and the
    knees fit the model."""
    c0 = time.thread_time()
    axes_known = carried_axes(known)
    bi = init.initialise(data.t, data.acc, data.gyr_c, data.Rf, data.rate, None if known is None
                         else known.vectors, axes_known, absent=data.absent)
    unfit = [k for k in ("knee_r", "knee_l") if not knee_fits(bi.joints.get(k))]

    def algebraic_only() -> WarmupFit:
        if known is None:
            return WarmupFit(bi, bi, {}, {}, time.thread_time() - c0)
        alg, first = aligned_on_tail(data, bi, known, opts.init_unrefined_s)
        return WarmupFit(alg, alg, {}, {}, time.thread_time() - c0, first)

    if not opts.warmup_refine or data.absent or unfit:
        return algebraic_only()
    sopts = SolveOptions(model=replace(opts.model, samples_per_keyframe=steps_per_keyframe(
        data.rate, opts.keyframe_rate_hz)))
    # the axes get the smoother's own priors (held_axis_sigma: the knee axes looser than the
    # offline solve's): the stream starts where that prior lets the gait take them, instead of
    # drifting there over its first minute with frames and hip adduction offsets in tow
    # (s02-treadmill calibrated: thigh frames 6-9 deg over 55 s; refined hip adduction
    # 2.29 -> 1.99, s01-home 1.14 -> 0.98, s01-treadmill 1.60 -> 1.63; see docs/accuracy.md)
    priors = None
    if known is not None:
        priors = priors_from_statics(known, sopts.model)
        priors.axis_sigma.update({n: held_axis_sigma(n, sopts.model.noise) for n in priors.axis_sigma})
    window = WindowData(data.t, data.acc, data.gyr, data.bias)
    try:
        res = solve_window(window, data.Rf, priors, sopts, known, initial=bi)
    except RuntimeError as exc:  # GTSAM's numerical failures; the algebraic identification stands
        log.warning("warm-up refinement failed (%s): streaming from the algebraic identification", exc)
        return algebraic_only()
    if not res.converged:
        log.warning("warm-up refinement did not converge: streaming from the algebraic identification")
        return algebraic_only()
    log.info("warm-up refined by batch LM over %.1f s: %d iterations, %.1f s CPU",
             data.t[-1] - data.t[0], res.iterations, res.cpu_s)
    axes = {n: res.statics.axes[n] for n in bi.axes if n in res.statics.axes}
    refined = init.BodyInit(dict(res.R), dict(res.statics.vectors), axes, bi.joints)
    return WarmupFit(bi, refined, dict(res.statics.gyr_bias), dict(res.statics.acc_bias),
                     time.thread_time() - c0)


def aligned_on_tail(data: WarmupData, bi: init.BodyInit, known: Statics,
                    tail_s: float) -> tuple[init.BodyInit, int]:
    """Known statics and no batch refinement: the algebraic heading alignment of the buffer's last
    ``tail_s`` seconds only, and the index of the first buffered step it covers.

    The alignment fits a linear drift of each relative heading, which the fused headings follow
    less well the longer the buffer: calibrated, unrefined, refined-stream hip adduction from a
    15 s buffer 2.17 (s01-treadmill) and 3.69 (s02-treadmill), from 5 s 1.68 and 2.94 deg (with
    the 15 s buffer's older steps kept at held heading offsets 2.04 and 3.50: the hip-rotation
    anchor takes its level from them). The knee model-fit figures stay those of the whole buffer."""
    n0 = int(np.searchsorted(data.t, data.t[-1] - tail_s))
    if n0 == 0:
        return bi, 0
    tail = warmup_slice(data, n0)
    a = init.initialise(tail.t, tail.acc, tail.gyr_c, tail.Rf, tail.rate, known.vectors,
                        carried_axes(known), absent=tail.absent)
    return init.BodyInit(a.R, a.vectors, a.axes, bi.joints), n0
