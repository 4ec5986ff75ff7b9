"""``simulate()``: subject + motion + sensors -> seven IMU streams with ground truth, in memory.

All times in a :class:`SimResult` are on the output time base of ``conventions.md``: the pelvis
IMU's clock, seconds since the first pelvis sample. Each segment's samples sit at that device's
own sampling instants (other clock, other start, drift), so their ``t_s`` differ from the pelvis
``t_s``; ``t_device_s`` is the device's own clock (what the wire carries).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from kinestream.conventions import JOINTS, SEGMENTS, all_joint_angles_deg
from kinestream.errors import KinestreamError
from kinestream.sim.kinematics import (
    Motion3,
    SegmentKinematics,
    chain,
    constant,
    elementary,
    joint_motion,
    point_on_body,
    specific_force,
)
from kinestream.sim.motion import KINDS, Motion, angle_slice, make_motion, pelvis_motion
from kinestream.sim.sensor import DeviceClock, DeviceErrors, SensorSpec, draw_clocks, draw_errors, measure
from kinestream.sim.subject import Subject, random_subject

log = logging.getLogger(__name__)

PROTOCOLS: tuple[str, ...] = ("xbus", "khub")
MIN_RATE_HZ, MAX_RATE_HZ = 60.0, 400.0
MAX_DURATION_S = 3600.0  #: longer runs: replay a capture in a loop (memory grows with duration)

#: segment -> parent segment (the pelvis has none)
PARENT: dict[str, str | None] = {
    "pelvis": None, "thigh_r": "pelvis", "thigh_l": "pelvis", "shank_r": "thigh_r", "shank_l": "thigh_l",
    "foot_r": "shank_r", "foot_l": "shank_l",
}
#: joint key -> (proximal, distal) segment
_JOINT_BY_DISTAL = {j.distal: j for j in JOINTS}


class SimulationError(KinestreamError):
    """The simulation request is invalid (names the parameter and the accepted range)."""


@dataclass
class SegmentData:
    """Samples of one simulated IMU (as a driver would deliver them, before clock alignment).

    Attributes:
        t_s: (M,) sampling instants on the pelvis clock, s (may start slightly before 0).
        t_device_s: (M,) the device's own clock, s since its first sample (khub: the hub clock, s
            since the first pelvis sample).
        seq: (M,) int64 sample counter, unwrapped (the wire carries it modulo 2^16 / 2^32).
        acc_m_s2: (M, 3) specific force, sensor frame, m/s².
        gyr_rad_s: (M, 3) angular rate, sensor frame, rad/s.
        clip: (M,) uint8 saturation bits (0-2 accelerometer x/y/z, 3-5 gyroscope x/y/z).
    """

    t_s: np.ndarray
    t_device_s: np.ndarray
    seq: np.ndarray
    acc_m_s2: np.ndarray
    gyr_rad_s: np.ndarray
    clip: np.ndarray


@dataclass
class Truth:
    """Ground truth of a simulation (nav frame z up; quaternions wxyz, sensor/segment -> nav).

    Attributes:
        t_s: (N,) pelvis sample times, s: the time base of ``angles_deg``, ``segment_q`` and
            ``joint_centres_m``.
        angles_deg: (N, 18) clinical joint angles, :data:`ANGLE_COLUMNS` order, degrees.
        segment_q: segment -> (N, 4) anatomical segment frame orientation at ``t_s``.
        joint_centres_m: ``hip_r``, ``knee_r``, ``ankle_r``, ... -> (N, 3) nav positions at ``t_s``, m.
        imu_q: segment -> (M, 4) IMU orientation at that segment's own sample times.
        imu_p_m: segment -> (M, 3) IMU position (nav, m) at its sample times.
        acc_true_m_s2 / gyr_true_rad_s: segment -> (M, 3) error-free sensor signals.
        acc_bias_m_s2 / gyr_bias_rad_s: segment -> (M, 3) true biases at the sample times.
        imu_to_joint_m: ``"<segment>/<joint>"`` -> (3,) vector from the IMU to the joint centre in
            the IMU frame, m, for the static mounting (soft tissue excluded).
        hinge_axis: ``"<segment>/<joint>"`` -> (3,) unit joint flexion axis (segment x, pointing to
            the subject's right) in that IMU's frame.
    """

    t_s: np.ndarray
    angles_deg: np.ndarray
    segment_q: dict[str, np.ndarray]
    joint_centres_m: dict[str, np.ndarray]
    imu_q: dict[str, np.ndarray] = field(default_factory=dict)
    imu_p_m: dict[str, np.ndarray] = field(default_factory=dict)
    acc_true_m_s2: dict[str, np.ndarray] = field(default_factory=dict)
    gyr_true_rad_s: dict[str, np.ndarray] = field(default_factory=dict)
    acc_bias_m_s2: dict[str, np.ndarray] = field(default_factory=dict)
    gyr_bias_rad_s: dict[str, np.ndarray] = field(default_factory=dict)
    imu_to_joint_m: dict[str, np.ndarray] = field(default_factory=dict)
    hinge_axis: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class SimResult:
    """Everything a simulation produced. ``segments`` and ``truth`` are described above."""

    kind: str
    duration_s: float
    seed: int
    subject_seed: int
    rate_hz: float
    protocol: str
    noise: bool
    soft_tissue: bool
    subject: Subject
    motion: Motion
    segments: dict[str, SegmentData]
    truth: Truth
    clocks: dict[str, DeviceClock]
    errors: dict[str, DeviceErrors]
    spec: SensorSpec

    def meta(self) -> dict:
        """JSON-ready description in the style of the reference recordings' ``meta.json``."""
        d = {
            "kind": self.kind, "seed": self.seed, "duration": self.duration_s, "protocol": self.protocol,
            "rate_hz": self.rate_hz, "noise": self.noise, "soft_tissue": self.soft_tissue,
        }
        d.update(self.subject.as_dict())
        d.update(self.motion.events())
        d["clocks"] = {s: c.as_dict() for s, c in self.clocks.items()}
        d["sensor_errors"] = {s: e.as_dict() for s, e in self.errors.items()}
        return d


def _seq(*parts: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(p) for p in parts])


def _lineage(segment: str) -> list[str]:
    out = [segment]
    while PARENT[out[-1]] is not None:
        out.append(PARENT[out[-1]])
    return out[::-1]


def segment_kinematics(
    motion: Motion, subject: Subject, t_s: np.ndarray, segments: tuple[str, ...] = SEGMENTS,
    channels: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> dict[str, SegmentKinematics]:
    """Anatomical frames and origins (with derivatives) of ``segments`` and their parents at ``t_s``."""
    c = channels if channels is not None else tuple(motion.channels(t_s, d) for d in range(3))
    need = []
    for seg in segments:
        for s in _lineage(seg):
            if s not in need:
                need.append(s)
    out: dict[str, SegmentKinematics] = {}
    for seg in need:
        if seg == "pelvis":
            p = np.stack([c[d][:, :3] for d in range(3)])
            out[seg] = SegmentKinematics(pelvis_motion(c), p[0], p[1], p[2])
            continue
        parent = out[PARENT[seg]]
        joint = _JOINT_BY_DISTAL[seg]
        sl = angle_slice(joint)
        rel = joint_motion(joint, c[0][:, sl], c[1][:, sl], c[2][:, sl])
        pos, vel, acc = point_on_body(parent.p, parent.v, parent.acc, parent.rot, subject.joint_offset(seg))
        out[seg] = SegmentKinematics(chain(parent.rot, rel), pos, vel, acc)
    return out


@dataclass(frozen=True)
class Slip:
    """A sensor slipping on its segment: from ``t_s`` for ``duration_s`` the IMU turns by
    ``angle_rad`` about the segment's long (z, superior) axis through the segment origin, carried
    around the limb (position and orientation), as a strap sliding round a thigh or shank does.
    The profile is a smootherstep (zero rate and acceleration at both ends); the mounting stays at
    the new place afterwards. Truth ``imu_to_joint_m`` / ``hinge_axis`` keep the original mounting.
    """

    segment: str
    t_s: float
    angle_rad: float
    duration_s: float = 0.5

    def profile(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Angle (rad), rate (rad/s) and angular acceleration (rad/s²) of the slip at ``t_s``."""
        d = max(float(self.duration_s), 1e-3)
        x = np.clip((np.asarray(t_s, float) - self.t_s) / d, 0.0, 1.0)
        inside = (x > 0.0) & (x < 1.0)
        ang = self.angle_rad * x ** 3 * (x * (6.0 * x - 15.0) + 10.0)
        rate = np.where(inside, self.angle_rad * 30.0 * x ** 2 * (x - 1.0) ** 2 / d, 0.0)
        acc = np.where(inside, self.angle_rad * 60.0 * x * (x - 1.0) * (2.0 * x - 1.0) / d ** 2, 0.0)
        return ang, rate, acc


def imu_kinematics(
    motion: Motion, subject: Subject, segment: str, t_s: np.ndarray, soft_tissue: bool = True,
    slips: tuple[Slip, ...] = (),
) -> tuple[Motion3, np.ndarray, np.ndarray]:
    """IMU orientation (with rates), position (nav, m) and acceleration (nav, m/s²) at ``t_s``.

    ``slips``: the :class:`Slip` events of this segment (others are ignored).
    """
    c = [motion.channels(t_s, d) for d in range(3)]
    kin = segment_kinematics(motion, subject, t_s, (segment,), tuple(c))[segment]
    mount = subject.mounts[segment]
    base = Motion.index(f"{segment}:rx")
    soft = [x[:, base:base + 6] * (1.0 if soft_tissue else 0.0) for x in c]
    st = chain(*(elementary(k, soft[0][:, k], soft[1][:, k], soft[2][:, k]) for k in range(3)))
    mine = [s for s in slips if s.segment == segment]
    if not mine:
        rot = chain(kin.rot, constant(mount.R, len(t_s)), st)
        pos, _, acc = point_on_body(kin.p, kin.v, kin.acc, kin.rot, mount.offset_m + soft[0][:, 3:],
                                    soft[1][:, 3:], soft[2][:, 3:])
        return rot, pos, acc
    n = len(t_s)
    ang, rate, accel = np.zeros(n), np.zeros(n), np.zeros(n)
    for s in mine:
        a, r, q = s.profile(t_s)
        ang, rate, accel = ang + a, rate + r, accel + q
    turn = elementary(2, ang, rate, accel)  # segment frame -> slipped frame, about segment z
    rot = chain(kin.rot, turn, constant(mount.R, n), st)
    # offset in the segment frame: Rz(θ) p, with p the (soft-tissue moving) mounting point
    p, dp, ddp = mount.offset_m + soft[0][:, 3:], soft[1][:, 3:], soft[2][:, 3:]
    Rz = turn.R
    cz, sz = np.cos(ang), np.sin(ang)
    dRz = np.zeros((n, 3, 3))  # dRz/dθ
    dRz[:, 0, 0], dRz[:, 0, 1], dRz[:, 1, 0], dRz[:, 1, 1] = -sz, -cz, cz, -sz
    ddRz = np.zeros((n, 3, 3))  # d²Rz/dθ²
    ddRz[:, 0, 0], ddRz[:, 0, 1], ddRz[:, 1, 0], ddRz[:, 1, 1] = -cz, sz, -sz, -cz
    mv = lambda R, v: np.einsum("nij,nj->ni", R, v)  # noqa: E731
    d = mv(Rz, p)
    dd = rate[:, None] * mv(dRz, p) + mv(Rz, dp)
    ddd = ((rate ** 2)[:, None] * mv(ddRz, p) + accel[:, None] * mv(dRz, p)
           + 2.0 * rate[:, None] * mv(dRz, dp) + mv(Rz, ddp))
    pos, _, acc = point_on_body(kin.p, kin.v, kin.acc, kin.rot, d, dd, ddd)
    return rot, pos, acc


_BLOCK = 20_000  #: samples per kinematics evaluation (bounds the memory of long runs)


def _blocks(n: int) -> list[slice]:
    return [slice(i, min(n, i + _BLOCK)) for i in range(0, n, _BLOCK)]


def _imu_signals(
    motion: Motion, subject: Subject, segment: str, t_s: np.ndarray, soft_tissue: bool,
    slips: tuple[Slip, ...] = (),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """IMU orientation (N, 3, 3), position (N, 3) m, true specific force and angular rate, in blocks."""
    n = len(t_s)
    R, pos, f, w = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    for sl in _blocks(n):
        rot, p, acc = imu_kinematics(motion, subject, segment, t_s[sl], soft_tissue, slips)
        R[sl], pos[sl], f[sl], w[sl] = rot.R, p, specific_force(rot.R, acc), rot.w
    return R, pos, f, w


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_quat(canonical=True, scalar_first=True)


def _static_vectors(subject: Subject) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """IMU->joint-centre vectors and flexion axes in IMU frames for the static mounts."""
    vec, axis = {}, {}
    for joint in JOINTS:
        for seg in (joint.proximal, joint.distal):
            m = subject.mounts[seg]
            if seg == joint.distal:
                centre = np.zeros(3)  # distal segment origin is the joint centre
            else:
                centre = subject.joint_offset(joint.distal)  # proximal frame coordinates of the centre
            key = f"{seg}/{joint.key}"
            vec[key] = m.R.T @ (centre - m.offset_m)
            axis[key] = m.R.T @ np.array([1.0, 0.0, 0.0])
    return vec, axis


def _check(kind: str, duration_s: float, rate_hz: float, protocol: str) -> None:
    if kind not in KINDS:
        raise SimulationError(f"unknown motion {kind!r}: choose one of {', '.join(KINDS)}")
    if not (MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ):
        raise SimulationError(
            f"rate {rate_hz:g} Hz is outside {MIN_RATE_HZ:g}-{MAX_RATE_HZ:g} Hz: pass --rate in that range"
        )
    if not (1.0 <= duration_s <= MAX_DURATION_S):
        raise SimulationError(
            f"duration {duration_s:g} s is outside 1-{MAX_DURATION_S:g} s: pass --duration in that range"
        )
    if protocol not in PROTOCOLS:
        raise SimulationError(f"unknown protocol {protocol!r}: choose one of {', '.join(PROTOCOLS)}")


def simulate(
    kind: str,
    duration_s: float,
    seed: int = 0,
    subject_seed: int | None = None,
    rate_hz: float = 200.0,
    noise: bool = True,
    soft_tissue: bool = True,
    protocol: str = "xbus",
    spec: SensorSpec | None = None,
    progress: Callable[[float, str], None] | None = None,
    mounting_seed: int | None = None,
    slips: tuple[Slip, ...] = (),
) -> SimResult:
    """Simulate seven IMUs on a random subject performing ``kind`` for ``duration_s`` seconds.

    Args:
        kind: ``treadmill``, ``home`` or ``calibration``.
        duration_s: length of the pelvis stream, s (1-3600; about 1 GB of memory per 1000 s at 200 Hz).
        seed: motion, clock and sensor-noise seed.
        subject_seed: anthropometry/mounting seed (defaults to ``seed``); the same subject seed
            gives the same subject for every motion.
        rate_hz: sample rate of every IMU, 60-400 Hz.
        noise: False gives ideal sensors (no bias, scale error, random walk or noise).
        soft_tissue: False fixes every IMU rigidly to its segment.
        protocol: ``xbus`` (one device per port, own clocks and drift) or ``khub`` (one hub clock);
            it decides the clock model, so pass the protocol you will write.
        spec: sensor error magnitudes (default :class:`SensorSpec`).
        progress: optional callback(fraction 0..1, label) for long runs.
        mounting_seed: re-draw only the IMU mountings (same anthropometry and, for the same
            ``seed``, the same motion): the subject strapped on the sensors again. None: the
            mountings of ``subject_seed``.
        slips: :class:`Slip` events (a sensor turning about its segment during the recording).

    Returns:
        :class:`SimResult`; deterministic for given arguments.

    Raises:
        SimulationError: an argument is out of range.
    """
    _check(kind, duration_s, rate_hz, protocol)
    spec = spec or SensorSpec()
    subject_seed = seed if subject_seed is None else int(subject_seed)
    report = progress or (lambda f, label: None)
    subject = random_subject(subject_seed, mounting_seed)
    report(0.0, "motion")
    motion = make_motion(kind, duration_s, subject, np.random.default_rng(_seq(seed, subject_seed, 1)))
    clock_rng = np.random.default_rng(_seq(seed, subject_seed, 2))
    clocks = draw_clocks(clock_rng, SEGMENTS, protocol, rate_hz, spec)

    segments: dict[str, SegmentData] = {}
    errors: dict[str, DeviceErrors] = {}
    n_pelvis = int(round(duration_s * rate_hz))
    truth_t = clocks["pelvis"].pelvis_time(clocks["pelvis"].device_time(np.arange(n_pelvis)))
    truth_t = truth_t - truth_t[0]
    truth = Truth(truth_t, np.empty((0, 18)), {}, {})
    for i, seg in enumerate(SEGMENTS):
        report(0.1 + 0.8 * i / len(SEGMENTS), f"sensor {seg}")
        clk = clocks[seg]
        n_max = int(np.ceil((duration_s - clk.start_s) * rate_hz * (1 + 1e-4))) + 1
        n = np.arange(n_max)
        t_dev = clk.device_time(n)
        t = clk.pelvis_time(t_dev)
        keep = t < truth_t[-1] + 0.5 / rate_hz
        n, t_dev, t = n[keep], t_dev[keep], t[keep]
        R_imu, pos, f_true, w_true = _imu_signals(motion, subject, seg, t, soft_tissue, tuple(slips))
        err = draw_errors(np.random.default_rng(_seq(seed, subject_seed, 3, i)), spec, rate_hz, noise)
        acc, gyr, b_a, b_g, clip = measure(np.random.default_rng(_seq(seed, subject_seed, 4, i)),
                                           err, spec, t, f_true, w_true)
        if protocol == "khub":
            t_dev = t  # a hub stamps every sensor with its one clock: the pelvis clock here
        segments[seg] = SegmentData(t, t_dev, clk.counter_origin + n.astype(np.int64), acc, gyr, clip)
        errors[seg] = err
        truth.imu_q[seg] = _quat_wxyz(R_imu)
        truth.imu_p_m[seg] = pos
        truth.acc_true_m_s2[seg] = f_true
        truth.gyr_true_rad_s[seg] = w_true
        truth.acc_bias_m_s2[seg] = b_a
        truth.gyr_bias_rad_s[seg] = b_g

    report(0.9, "truth")
    frames = {seg: np.empty((len(truth_t), 3, 3)) for seg in SEGMENTS}
    centres = {joint.key: np.empty((len(truth_t), 3)) for joint in JOINTS}
    for sl in _blocks(len(truth_t)):
        kin = segment_kinematics(motion, subject, truth_t[sl])
        for seg in SEGMENTS:
            frames[seg][sl] = kin[seg].rot.R
        for joint in JOINTS:
            centres[joint.key][sl] = kin[joint.distal].p
    truth.angles_deg = all_joint_angles_deg(frames)
    truth.segment_q = {seg: _quat_wxyz(R) for seg, R in frames.items()}
    truth.joint_centres_m = centres
    truth.imu_to_joint_m, truth.hinge_axis = _static_vectors(subject)
    report(1.0, "done")
    log.info("simulated %s, %.1f s at %g Hz, subject %d, seed %d", kind, duration_s, rate_hz,
             subject_seed, seed)
    return SimResult(kind, float(duration_s), int(seed), subject_seed, float(rate_hz), protocol, noise,
                     soft_tissue, subject, motion, segments, truth, clocks, errors, spec)


__all__ = ["PROTOCOLS", "SegmentData", "SimResult", "SimulationError", "Slip", "Truth", "imu_kinematics",
           "segment_kinematics", "simulate"]
