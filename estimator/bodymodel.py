"""Graph assembly of the seven-IMU lower-body model for one window (model.md §1–2, paper §3.3).

The builders are small functions so the batch solve and a fixed-lag smoother can share them:

* :func:`add_imu_factor` — GTSAM ``ImuFactor`` between keyframes k and k+1 of one IMU (static bias).
* :func:`add_keyframe_factors` — per keyframe: 7 angular-velocity factors, 6 joint-centre factors,
  and the two-frame hinge factors of the knees (always), hips (shared pelvis axis) and ankles (loose).
* :func:`add_static_factors` — priors on vectors and axes, segment length/limit/equality and
  knee-axis-to-segment angle factors, bias priors.
* :func:`add_gauge` — pelvis first pose (position + nav heading) and a weak velocity prior.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from kinestream.conventions import GRAVITY, SEGMENTS
from kinestream.estimator import keys as K
from kinestream.estimator.factors_angvel import angvel_factor
from kinestream.estimator.factors_hinge import hinge_factor
from kinestream.estimator.factors_joint import joint_centre_factor
from kinestream.estimator.factors_keyframe import angvels_factor, hinges_factor, joint_centres_factor
from kinestream.estimator.factors_segment import (
    axis_angle_factor,
    equality_factor,
    length_factor,
    limit_factor,
)
from kinestream.estimator.keyframes import keyframe_indices, preintegrate
from kinestream.estimator.noise import NoiseParams, diag, iso, pelvis_gauge_noise, preintegration_params

JOINT_SEGMENTS = {"hip": ("pelvis", "thigh"), "knee": ("thigh", "shank"), "ankle": ("shank", "foot")}


@dataclass(frozen=True)
class ModelOptions:
    """Structure of the graph.

    Attributes:
        samples_per_keyframe: IMU samples preintegrated per keyframe (200 Hz data: 40 → 5 Hz).
        merged: evaluate each per-keyframe factor family in one vectorised call
            (:mod:`~kinestream.estimator.factors_keyframe`; same residuals, ~3× faster).
        hip_hinge: loose hip hinge with one shared pelvis axis (paper augmentation 2), written in the
            pelvis frame: the thighs' rates relative to the pelvis lie along that axis.
        hip_hinge_thigh: also write it in each thigh's frame about a per-thigh axis (bioslam's second
            pair of hip factors). Off by default: seen from a thigh, the pelvis's own tilt and
            obliquity rates are motion off any thigh-fixed axis, and being small they are fitted
            by turning the thigh about the vertical: on s01-treadmill that half alone puts the
            thighs 10-19° from their true heading relative to the pelvis, and with both halves
            they sat 3° / 6° off (right / left), against 2° / 3.5° with the pelvis half alone
            (docs/accuracy.md). Off, the per-thigh hip axes are not in the graph; their
            identified values are kept in the statics (the slip monitor uses them).
        ankle_hinge: loose ankle hinge.
        segment_factors: length priors, one-sided limits, left/right equality, knee axis angle.
        axis_angle_deg: knee axis to femur / tibia angle prior, degrees (both legs; axes point right).
        noise: all noise values.
    """

    samples_per_keyframe: int = 40
    merged: bool = True
    hip_hinge: bool = True
    hip_hinge_thigh: bool = False
    ankle_hinge: bool = True
    segment_factors: bool = True
    axis_angle_deg: float = 90.0
    noise: NoiseParams = field(default_factory=NoiseParams)


@dataclass
class StaticPriors:
    """Prior means and sigmas of the static variables (IMU frames; m, unit vectors).

    ``acc_bias_sigma``: one-sigma of the accelerometer bias priors, m/s² (None: the noise model's
    ``bias_acc_sigma``).
    """

    vectors: dict[str, np.ndarray]
    axes: dict[str, np.ndarray]
    vector_sigma: dict[str, float]
    axis_sigma: dict[str, float]
    acc_bias_sigma: float | None = None


@dataclass
class WindowData:
    """IMU data of one window on the common grid (raw: biases not removed).

    Attributes:
        t_s: (N,) s. acc/gyr: segment -> (N, 3) m/s², rad/s. gyr_bias: segment -> (3,) rad/s,
        the bias linearisation point (e.g. the fusion estimate).
    """

    t_s: np.ndarray
    acc: dict[str, np.ndarray]
    gyr: dict[str, np.ndarray]
    gyr_bias: dict[str, np.ndarray]
    acc_bias: dict[str, np.ndarray] = field(default_factory=dict)

    def bias(self, seg: str) -> gtsam.imuBias.ConstantBias:
        return gtsam.imuBias.ConstantBias(self.acc_bias.get(seg, np.zeros(3)), self.gyr_bias[seg])


def add_imu_factor(graph: gtsam.NonlinearFactorGraph, seg: str, k: int,
                   pim: gtsam.PreintegratedImuMeasurements) -> None:
    """IMU preintegration factor of ``seg`` between keyframes k and k+1 (static bias key)."""
    graph.add(gtsam.ImuFactor(K.pose(seg, k), K.vel(seg, k), K.pose(seg, k + 1), K.vel(seg, k + 1),
                              K.bias(seg), pim))


def add_keyframe_factors(graph: gtsam.NonlinearFactorGraph, k: int, gyr_k: dict[str, np.ndarray],
                         opts: ModelOptions) -> None:
    """Angular-velocity, joint-centre and hinge factors of keyframe ``k``.

    ``gyr_k``: segment -> raw gyro sample at the keyframe (rad/s, IMU frame). A segment missing from it
    (an IMU without data at this keyframe) gets no factor, nor do the joints it belongs to.
    """
    if opts.merged:
        _add_keyframe_factors_merged(graph, k, gyr_k, opts)
        return
    nz = opts.noise
    n_w = iso(3, nz.angvel_sigma)
    n_j = iso(3, nz.joint_centre_sigma)
    sig_h = {"knee": nz.hinge_sigma_knee, "hip": nz.hinge_sigma_hip, "ankle": nz.hinge_sigma_ankle}
    for seg in SEGMENTS:
        if seg in gyr_k:
            graph.add(angvel_factor(K.angvel(seg, k), K.bias(seg), gyr_k[seg], n_w))
    for joint, centre, hinge in _joint_keys(k, opts, gyr_k):
        graph.add(joint_centre_factor(*centre, n_j))
        if hinge is not None:
            graph.add(hinge_factor(*hinge, iso(2 if hinge[5] is None else 4, sig_h[joint])))


def _joint_keys(k: int, opts: ModelOptions, present):
    """(joint name, centre keys, hinge keys or None) of the joints at keyframe k whose two segments
    are both in ``present``."""
    axes = set(used_axes(opts))
    for side in ("r", "l"):
        for joint, (p, d) in JOINT_SEGMENTS.items():
            pseg = "pelvis" if p == "pelvis" else f"{p}_{side}"
            dseg = f"{d}_{side}"
            if pseg not in present or dseg not in present:
                continue
            vp, vd = K.joint_vectors(joint, side)
            centre = (K.pose(pseg, k), K.pose(dseg, k), K.vector(vp), K.vector(vd))
            hinge = None
            if not (joint == "hip" and not opts.hip_hinge or joint == "ankle" and not opts.ankle_hinge):
                ap, ad = K.joint_axes(joint, side)
                hinge = (K.pose(pseg, k), K.angvel(pseg, k), K.pose(dseg, k), K.angvel(dseg, k),
                         K.axis(ap), K.axis(ad) if ad in axes else None)
            yield joint, centre, hinge


def _add_keyframe_factors_merged(graph: gtsam.NonlinearFactorGraph, k: int, gyr_k: dict[str, np.ndarray],
                                 opts: ModelOptions) -> None:
    nz = opts.noise
    sig = {"knee": nz.hinge_sigma_knee, "hip": nz.hinge_sigma_hip, "ankle": nz.hinge_sigma_ankle}
    graph.add(angvels_factor([(K.angvel(s, k), K.bias(s), gyr_k[s]) for s in SEGMENTS if s in gyr_k],
                             nz.angvel_sigma))
    joints = list(_joint_keys(k, opts, gyr_k))
    if joints:
        graph.add(joint_centres_factor([c for _, c, _ in joints], nz.joint_centre_sigma))
    hinges = [(h, sig[j]) for j, _, h in joints if h is not None]
    if hinges:
        graph.add(hinges_factor([h for h, _ in hinges], [s for _, s in hinges]))


def used_axes(opts: ModelOptions) -> list[str]:
    """Axis names present in the graph for these options."""
    out = []
    for name, (_, joint) in K.AXES.items():
        j = joint.split("_")[0]
        if j == "hip" and not opts.hip_hinge or j == "ankle" and not opts.ankle_hinge:
            continue
        if _thigh_hip_axis(name) and not opts.hip_hinge_thigh:
            continue
        out.append(name)
    return out


def _thigh_hip_axis(name: str) -> bool:
    seg, joint = K.AXES[name]
    return joint.startswith("hip") and seg != "pelvis"


def held_axes(opts: ModelOptions) -> list[str]:
    """Axis names the model keeps from the identification without estimating them: the per-thigh
    hip axes of a hip hinge written in the pelvis frame only (``ModelOptions.hip_hinge_thigh``)."""
    if not opts.hip_hinge or opts.hip_hinge_thigh:
        return []
    return [name for name in K.AXES if _thigh_hip_axis(name)]


def add_static_factors(graph: gtsam.NonlinearFactorGraph, priors: StaticPriors, data: WindowData,
                       opts: ModelOptions) -> None:
    """Priors on vectors, axes and biases; segment factors."""
    nz = opts.noise
    for name, mean in priors.vectors.items():
        graph.add(gtsam.PriorFactorPoint3(K.vector(name), np.asarray(mean, float),
                                          iso(3, priors.vector_sigma[name])))
    for name in used_axes(opts):
        graph.add(gtsam.PriorFactorUnit3(K.axis(name), gtsam.Unit3(np.asarray(priors.axes[name], float)),
                                         iso(2, priors.axis_sigma[name])))
    acc_sigma = nz.bias_acc_sigma if priors.acc_bias_sigma is None else priors.acc_bias_sigma
    n_bias = diag([acc_sigma] * 3 + [nz.bias_gyr_sigma] * 3)
    for seg in SEGMENTS:
        graph.add(gtsam.PriorFactorConstantBias(K.bias(seg), data.bias(seg), n_bias))
    if not opts.segment_factors:
        return
    n_lim = iso(1, nz.limit_sigma)
    n_eq = iso(1, nz.equality_sigma)
    n_ang = iso(1, nz.axis_angle_sigma)
    segs = (("thigh", "hip", "knee", nz.femur_length, nz.femur_length_sigma, nz.femur_min, nz.femur_max),
            ("shank", "knee", "ankle", nz.tibia_length, nz.tibia_length_sigma, nz.tibia_min, nz.tibia_max))
    for imu, prox, dist, L, sL, lo, hi in segs:
        pair = {}
        for side in ("r", "l"):
            vp = K.vector(f"{imu}_{side}>{prox}_{side}")
            vd = K.vector(f"{imu}_{side}>{dist}_{side}")
            pair[side] = (vp, vd)
            graph.add(length_factor(vp, vd, L, iso(1, sL)))
            graph.add(limit_factor(vp, vd, hi, True, n_lim))
            graph.add(limit_factor(vp, vd, lo, False, n_lim))
            graph.add(axis_angle_factor(K.axis(f"knee_{side}@{imu}_{side}"), vp, vd,
                                        np.radians(opts.axis_angle_deg), n_ang))
        graph.add(equality_factor(*pair["r"], *pair["l"], n_eq))
    hr, hl = K.vector("pelvis>hip_r"), K.vector("pelvis>hip_l")
    graph.add(length_factor(hr, hl, nz.hip_width, iso(1, nz.hip_width_sigma)))
    graph.add(limit_factor(hr, hl, nz.hip_width_max, True, n_lim))
    graph.add(limit_factor(hr, hl, nz.hip_width_min, False, n_lim))


def add_gauge(graph: gtsam.NonlinearFactorGraph, pose0: gtsam.Pose3, opts: ModelOptions) -> None:
    """Pelvis first pose (tight position and heading, weak tilt) and a weak zero-velocity prior."""
    nz = opts.noise
    graph.add(gtsam.PriorFactorPose3(K.pose("pelvis", 0), pose0,
                                     pelvis_gauge_noise(nz, pose0.rotation().matrix())))
    graph.add(gtsam.PriorFactorVector(K.vel("pelvis", 0), np.zeros(3), iso(3, nz.gauge_velocity_sigma)))


def chain_positions(R_kf: dict[str, np.ndarray], vectors: dict[str, np.ndarray],
                    p_pelvis: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """IMU positions (N, 3) that make every joint centre coincide, given the pelvis IMU positions
    (default: at the origin)."""
    p = {"pelvis": np.zeros((len(R_kf["pelvis"]), 3)) if p_pelvis is None else np.asarray(p_pelvis)}
    for side in ("r", "l"):
        prev = "pelvis"
        for joint, (_, d) in JOINT_SEGMENTS.items():
            dseg = f"{d}_{side}"
            vp, vd = K.joint_vectors(joint, side)
            centre = p[prev] + np.einsum("nij,j->ni", R_kf[prev], vectors[vp])
            p[dseg] = centre - np.einsum("nij,j->ni", R_kf[dseg], vectors[vd])
            prev = dseg
    return p


def pelvis_trajectory(t_s: np.ndarray, R_pelvis: np.ndarray, acc_pelvis: np.ndarray,
                      highpass_hz: float = 0.3) -> np.ndarray:
    """Initial pelvis IMU positions (N, 3), m: nav acceleration integrated twice, each integral
    high-passed (zero phase) so sensor errors cannot drift; only a starting point for LM."""
    from scipy.signal import butter, filtfilt

    rate = 1.0 / float(np.median(np.diff(t_s)))
    a = np.einsum("nij,nj->ni", R_pelvis, acc_pelvis) + np.array([0.0, 0.0, -GRAVITY])
    if len(t_s) < 50:
        return np.zeros_like(a)
    b, c = butter(2, highpass_hz / (0.5 * rate), btype="highpass")
    dt = np.gradient(t_s)[:, None]
    a = filtfilt(b, c, a, axis=0)
    v = filtfilt(b, c, np.cumsum(a * dt, axis=0), axis=0)
    return filtfilt(b, c, np.cumsum(v * dt, axis=0), axis=0)


def initial_states(t_s: np.ndarray, R: dict[str, np.ndarray], acc_pelvis: np.ndarray,
                   vectors: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Full-rate initial positions and velocities (segment -> (N, 3), nav, m and m/s) that satisfy the
    joint-centre constraints exactly and follow the pelvis accelerations."""
    p = chain_positions(R, vectors, pelvis_trajectory(t_s, R["pelvis"], acc_pelvis))
    v = {seg: np.gradient(p[seg], t_s, axis=0) for seg in p}
    return p, v


@dataclass
class WindowGraph:
    """A built window: graph, initial values and the keyframe sample indices."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    kf_idx: np.ndarray
    opts: ModelOptions


def build_window(data: WindowData, R_init: dict[str, np.ndarray], vectors0: dict[str, np.ndarray],
                 axes0: dict[str, np.ndarray], priors: StaticPriors, opts: ModelOptions) -> WindowGraph:
    """Graph and initial values of one window.

    Args:
        data: IMU data on the common grid.
        R_init: segment -> (N, 3, 3) heading-aligned IMU→nav orientations (initial values).
        vectors0, axes0: initial static values (IMU frames).
        priors: prior means and sigmas of the static variables.
    """
    kf = keyframe_indices(len(data.t_s), opts.samples_per_keyframe)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    pparams = preintegration_params(opts.noise, GRAVITY)
    R_kf = {seg: R_init[seg][kf] for seg in SEGMENTS}
    pos, vel = initial_states(data.t_s, R_init, data.acc["pelvis"], vectors0)
    for seg in SEGMENTS:
        b = data.bias(seg)
        values.insert(K.bias(seg), b)
        for k, i in enumerate(kf):
            values.insert(K.pose(seg, k), gtsam.Pose3(gtsam.Rot3(R_kf[seg][k]), pos[seg][i]))
            values.insert(K.vel(seg, k), vel[seg][i])
            values.insert(K.angvel(seg, k), data.gyr[seg][i] - b.gyroscope())
            if k + 1 < len(kf):
                pim = preintegrate(pparams, data.t_s, data.acc[seg], data.gyr[seg], i, kf[k + 1], b)
                add_imu_factor(graph, seg, k, pim)
    for name, v in vectors0.items():
        values.insert(K.vector(name), np.asarray(v, float))
    for name in used_axes(opts):
        values.insert(K.axis(name), gtsam.Unit3(np.asarray(axes0[name], float)))
    for k, i in enumerate(kf):
        add_keyframe_factors(graph, k, {seg: data.gyr[seg][i] for seg in SEGMENTS}, opts)
    add_static_factors(graph, priors, data, opts)
    add_gauge(graph, values.atPose3(K.pose("pelvis", 0)), opts)
    return WindowGraph(graph, values, kf, opts)
