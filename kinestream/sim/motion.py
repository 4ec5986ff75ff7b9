"""Motion plans: treadmill walking, home walking and the calibration task, as smooth channels.

A :class:`Motion` is a set of scalar channels sampled on a 250 Hz control grid and interpolated by
one quintic spline, so every channel is C4-smooth and its derivatives are exact:

* pelvis: ``px, py, pz`` (origin = mid hip centres, nav, m), ``yaw, pitch, roll`` (rad) with the
  pelvis frame R = Rz(yaw) Rx(pitch) Ry(roll); anterior pelvic tilt is negative ``pitch``;
* the 18 clinical joint angles of ``conventions.md`` in :data:`ANGLE_COLUMNS` order (rad);
* per IMU, soft-tissue motion: ``<seg>:rx, ry, rz`` (rad, rotation of the IMU on its mount,
  R_st = Rx Ry Rz) and ``<seg>:dx, dy, dz`` (m, displacement in the segment frame).

Gait curves are periodic shapes over the gait phase (heel strike at phase 0), scaled per subject
and per stride (stride-to-stride variability); the left leg runs half a cycle behind. The pelvis
height keeps the lower ankle at the subject's ankle height (a soft minimum), so feet stay roughly
on the floor; overground, the pelvis moves forward at the speed the leg swing implies.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline, make_interp_spline

from kinestream.conventions import ANGLE_COLUMNS, JOINTS, SEGMENTS, joint_slice
from kinestream.sim.kinematics import chain, elementary, joint_motion
from kinestream.sim.subject import Subject

log = logging.getLogger(__name__)

KINDS: tuple[str, ...] = ("treadmill", "home", "calibration")
CONTROL_RATE_HZ = 250.0
PELVIS_CHANNELS: tuple[str, ...] = ("px", "py", "pz", "yaw", "pitch", "roll")
SOFT_CHANNELS: tuple[str, ...] = ("rx", "ry", "rz", "dx", "dy", "dz")
CHANNELS: tuple[str, ...] = (
    PELVIS_CHANNELS + ANGLE_COLUMNS + tuple(f"{s}:{c}" for s in SEGMENTS for c in SOFT_CHANNELS)
)
_IDX = {name: i for i, name in enumerate(CHANNELS)}

# Gait shapes over the cycle (phase 0 = heel strike), degrees. "thigh" is the thigh's sagittal
# angle to the pelvis-free vertical; hip flexion = thigh angle + anterior pelvic tilt.
_GAIT_KEYS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "thigh": ((0, .12, .3, .5, .6, .75, .87), (22, 20, 8, -10, -4, 18, 25)),
    "hip_adduction": ((0, .15, .45, .65, .85), (0, 6, 2, -5, -1.5)),
    "hip_rotation": ((0, .2, .5, .7, .9), (3, 5, -3, -4, 2)),
    "knee_flexion": ((0, .15, .4, .6, .72, .85, .97), (3, 17, 5, 38, 62, 35, 3)),
    "knee_adduction": ((0, .3, .7, .9), (0, 1, 3, 1)),
    "knee_rotation": ((0, .15, .6, .8), (2, 7, -1, 1)),
    "ankle_dorsiflexion": ((0, .08, .45, .62, .75, .9), (0, -6, 12, -17, -5, 2)),
    "ankle_inversion": ((0, .1, .45, .62, .8), (2, -5, 0, 7, 3)),
    "ankle_rotation": ((0, .3, .62, .85), (0, -3, 4, 1)),
}
_GAIT_SHAPES = {
    k: CubicSpline(np.r_[x, 1.0], np.r_[y, y[0]], bc_type="periodic") for k, (x, y) in _GAIT_KEYS.items()
}
_DOFS = ("hip_flexion", "hip_adduction", "hip_rotation", "knee_flexion", "knee_adduction",
         "knee_rotation", "ankle_dorsiflexion", "ankle_inversion", "ankle_rotation")


@dataclass
class Motion:
    """A generated motion: channel splines plus the event lists written to ``meta.json``.

    Attributes:
        kind: ``treadmill``, ``home`` or ``calibration``.
        duration_s: nominal duration, s (channels are defined from -1 s to duration + 1 s).
        spline: vector-valued quintic spline of all :data:`CHANNELS` over time (s).
        turns: [start_s, angle_rad, duration_s] per turn.
        pauses: [start_s, duration_s] per standing pause.
        sits: [start_s, duration_s] per sitting period (transitions included).
        moves: [name, side, start_s, duration_s] per calibration movement.
        heel_strikes: side -> heel-strike times, s.
        walk_speed_m_s: nominal walking speed, m/s (treadmill belt speed).
        stride_s: nominal stride time, s.
    """

    kind: str
    duration_s: float
    spline: object
    turns: list = field(default_factory=list)
    pauses: list = field(default_factory=list)
    sits: list = field(default_factory=list)
    moves: list = field(default_factory=list)
    heel_strikes: dict = field(default_factory=dict)
    walk_speed_m_s: float = 0.0
    stride_s: float = 0.0

    def channels(self, t_s: np.ndarray, deriv: int = 0) -> np.ndarray:
        """(N, len(CHANNELS)) channel values (deriv 0), rates (1) or accelerations (2) at ``t_s``."""
        return self.spline(np.asarray(t_s, dtype=float), deriv)

    @staticmethod
    def index(name: str) -> int:
        return _IDX[name]

    def events(self) -> dict:
        return {
            "turns": self.turns, "pauses": self.pauses, "sits": self.sits, "moves": self.moves,
            "walk_speed_m_s": self.walk_speed_m_s, "stride_s": self.stride_s,
            "heel_strikes": {k: [round(float(x), 6) for x in v] for k, v in self.heel_strikes.items()},
        }


def angle_slice(joint) -> slice:
    """Columns of one joint's three clinical angles in :data:`CHANNELS`."""
    sl = joint_slice(joint)
    return slice(len(PELVIS_CHANNELS) + sl.start, len(PELVIS_CHANNELS) + sl.stop)


def smootherstep(x: np.ndarray) -> np.ndarray:
    """C2 ramp from 0 (x <= 0) to 1 (x >= 1)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6 * x - 15) + 10)


def _ramp(t: np.ndarray, t0: float, dur: float) -> np.ndarray:
    return smootherstep((t - t0) / dur)


def _window(t: np.ndarray, t0: float, t1: float, ramp: float) -> np.ndarray:
    """1 inside [t0 + ramp, t1 - ramp], smooth ramps at both ends, 0 outside [t0, t1]."""
    return _ramp(t, t0, ramp) * (1.0 - _ramp(t, t1 - ramp, ramp))


def _stride_values(phase: np.ndarray, per_stride: np.ndarray) -> np.ndarray:
    """Cosine interpolation of per-stride random values over the (continuous) gait phase."""
    k = np.floor(phase).astype(int)
    f = phase - k
    k = np.clip(k, 0, len(per_stride) - 2)
    s = 0.5 - 0.5 * np.cos(np.pi * f)
    return per_stride[k] * (1 - s) + per_stride[k + 1] * s


class _Gait:
    """Per-subject gait style with per-stride variability (all angles in degrees)."""

    def __init__(self, rng: np.random.Generator, n_strides: int):
        self.scale = {k: rng.uniform(0.85, 1.15) for k in _GAIT_SHAPES}
        self.offset = {k: rng.normal(0.0, 1.0) for k in _GAIT_SHAPES}
        self.stride_scale = {k: 1.0 + 0.04 * rng.standard_normal(n_strides + 2) for k in _GAIT_SHAPES}
        self.stride_offset = {k: 0.6 * rng.standard_normal(n_strides + 2) for k in _GAIT_SHAPES}

    def curve(self, name: str, phase: np.ndarray, amp: np.ndarray | float = 1.0) -> np.ndarray:
        shape = _GAIT_SHAPES[name]
        mean = float(shape.integrate(0.0, 1.0))
        base = (shape(np.mod(phase, 1.0)) - mean) * self.scale[name] * amp + mean
        var_s = _stride_values(phase, self.stride_scale[name])
        var_o = _stride_values(phase, self.stride_offset[name])
        return (base - mean) * var_s + mean + self.offset[name] + var_o

    def stride_length_m(self, subject: Subject) -> float:
        """Distance the stance foot moves back relative to the hip per stride at nominal speed, m."""
        ph = np.linspace(0.0, 0.6, 61)
        thigh = np.radians(_GAIT_SHAPES["thigh"](ph) * self.scale["thigh"])
        knee = np.radians(_GAIT_SHAPES["knee_flexion"](ph) * self.scale["knee_flexion"])
        x = subject.thigh_m * np.sin(thigh) + subject.shank_m * np.sin(thigh - knee)
        return float((x[0] - x[-1]) / 0.6)


def _soft_min(a: np.ndarray, b: np.ndarray, k: float = 0.004) -> np.ndarray:
    m = np.minimum(a, b)
    return m - k * np.log(np.exp(-(a - m) / k) + np.exp(-(b - m) / k))


def _gaussian_smooth(x: np.ndarray, sigma_s: float) -> np.ndarray:
    """Zero-phase Gaussian low-pass of a control-grid signal (edges padded with the end values)."""
    half = int(np.ceil(4 * sigma_s * CONTROL_RATE_HZ))
    u = np.arange(-half, half + 1) / CONTROL_RATE_HZ
    ker = np.exp(-0.5 * (u / sigma_s) ** 2)
    ker /= ker.sum()
    return np.convolve(np.pad(x, half, mode="edge"), ker, mode="valid")


def _pelvis_height(subject: Subject, ch: np.ndarray) -> np.ndarray:
    """Pelvis-origin height that puts the lower ankle centre at the ankle height (soft minimum), m."""
    n = len(ch)
    zero = np.zeros(n)
    pel = chain(
        elementary(2, ch[:, _IDX["yaw"]], zero, zero),
        elementary(0, ch[:, _IDX["pitch"]], zero, zero),
        elementary(1, ch[:, _IDX["roll"]], zero, zero),
    )
    ankle_z = []
    z3 = np.zeros((n, 3))
    for side in ("r", "l"):
        hip, knee = (j for j in JOINTS if j.side == side and j.name in ("hip", "knee"))
        rth = chain(pel, joint_motion(hip, ch[:, angle_slice(hip)], z3, z3))
        rsh = chain(rth, joint_motion(knee, ch[:, angle_slice(knee)], z3, z3))
        z = (pel.R @ subject.joint_offset(f"thigh_{side}"))[:, 2]
        z += (rth.R @ subject.joint_offset(f"shank_{side}"))[:, 2]
        z += (rsh.R @ subject.joint_offset(f"foot_{side}"))[:, 2]
        ankle_z.append(z)
    height = subject.ankle_height_m - _soft_min(ankle_z[0], ankle_z[1], k=0.01)
    # low-pass (zero phase): a rigid-contact height has unrealistic vertical accelerations at the
    # change of support; real pelvis vertical acceleration during walking stays within ~±0.5 g.
    return _gaussian_smooth(height, sigma_s=0.045)  # -3 dB near 3 Hz


def _heel_strikes(t: np.ndarray, phase: np.ndarray, walk: np.ndarray) -> np.ndarray:
    k = np.floor(phase)
    idx = np.nonzero((np.diff(k) > 0) & (walk[1:] > 0.3))[0] + 1
    return t[idx]


def _ringing(t: np.ndarray, strikes: np.ndarray, weights: np.ndarray, tau: float, freq: float) -> np.ndarray:
    """Sum of heel-strike ringing bursts, unit peak: (u/tau)^2 e^(-u/tau) sin(2 pi f u), u = t - t_k."""
    out = np.zeros_like(t)
    dt = t[1] - t[0]
    for tk, wk in zip(strikes, weights, strict=True):
        i0 = int(np.searchsorted(t, tk))
        i1 = min(len(t), i0 + int(12 * tau / dt) + 2)
        u = t[i0:i1] - tk
        out[i0:i1] += wk * (u / tau) ** 2 * np.exp(-u / tau) * np.sin(2 * np.pi * freq * u) / (4 * np.exp(-2))
    return out


def _soft_tissue(
    rng: np.random.Generator, t: np.ndarray, phases: dict[str, np.ndarray], activity: dict[str, np.ndarray],
    strikes: dict[str, np.ndarray], ch: np.ndarray,
) -> None:
    """Fill the soft-tissue channels: phase-locked wobble (0.5-2 deg) plus heel-strike ringing.

    ``phases``/``activity``: per side, the movement phase (cycles) and a 0..1 activity level that
    scales the wobble; ``strikes``: per side, heel-strike times (s) that start a ringing burst.
    """
    walk_at = {s: np.interp(strikes[s], t, activity[s]) for s in strikes}
    for seg in SEGMENTS:
        side = "r" if seg == "pelvis" else seg[-1]
        phase = phases[side]
        walk = np.maximum(activity["r"], activity["l"]) if seg == "pelvis" else activity[side]
        level = np.radians(rng.uniform(0.5, 2.0))  # peak wobble, rad
        ring_factor = {"pelvis": 0.3, "thigh": 0.6, "shank": 1.0, "foot": 0.8}[seg.split("_")[0]]
        ring_level = np.radians(ring_factor * rng.uniform(0.6, 1.4))
        tau, freq = rng.uniform(0.012, 0.02), rng.uniform(12.0, 20.0)
        if seg == "pelvis":
            both = np.r_[strikes["r"], strikes["l"]]
            ring = _ringing(t, both, np.r_[walk_at["r"], walk_at["l"]], tau, freq)
        else:
            ring = _ringing(t, strikes[side], walk_at[side], tau, freq)
        for axis in range(3):
            harm = rng.normal(0.0, 1.0, (3, 2)) * np.array([[1.0], [0.6], [0.35]])
            wob = sum(harm[h, 0] * np.sin(2 * np.pi * (h + 1) * phase) + harm[h, 1] * np.cos(
                2 * np.pi * (h + 1) * phase) for h in range(3))
            wob *= level / max(1e-9, np.abs(harm).sum()) / np.sqrt(3)
            ch[:, _IDX[f"{seg}:r{'xyz'[axis]}"]] = walk * wob + ring_level * rng.normal(0, 0.6) * ring
            disp = 0.001 * rng.uniform(0.3, 1.0)
            ch[:, _IDX[f"{seg}:d{'xyz'[axis]}"]] = (
                walk * 0.5 * disp * np.sin(2 * np.pi * phase + rng.uniform(0, 2 * np.pi))
                + ring_factor * disp * rng.normal(0, 0.6) * ring
            )


def _set_leg(ch: np.ndarray, side: str, values: dict[str, np.ndarray], tilt: np.ndarray) -> None:
    """Write one leg's clinical angles (deg inputs, 'thigh' = sagittal thigh angle) into ``ch`` (rad)."""
    for dof in _DOFS:
        v = values["thigh"] + tilt if dof == "hip_flexion" else values[dof]
        ch[:, _IDX[f"{dof}_{side}"]] = np.radians(v)


def _standing_pose(rng: np.random.Generator) -> dict[str, float]:
    return {
        "thigh": rng.normal(0.0, 1.5), "hip_adduction": rng.normal(0.0, 1.0),
        "hip_rotation": rng.normal(0.0, 2.0), "knee_flexion": rng.uniform(1.0, 6.0),
        "knee_adduction": rng.normal(0.0, 1.0), "knee_rotation": rng.normal(0.0, 2.0),
        "ankle_dorsiflexion": rng.uniform(0.0, 4.0), "ankle_inversion": rng.normal(0.0, 1.0),
        "ankle_rotation": rng.normal(0.0, 2.0),
    }


_SIT_POSE = {"thigh": 88.0, "hip_adduction": -3.0, "hip_rotation": 0.0, "knee_flexion": 92.0,
             "knee_adduction": 0.0, "knee_rotation": 2.0, "ankle_dorsiflexion": 5.0,
             "ankle_inversion": 0.0, "ankle_rotation": 0.0}


def _walking_schedule(kind: str, duration: float, rng: np.random.Generator, t: np.ndarray):
    """Walking intensity, sitting level, speed factor and heading over the control grid + events."""
    walk = np.zeros_like(t)
    sit = np.zeros_like(t)
    speed = np.ones_like(t)
    heading = np.full_like(t, rng.uniform(-np.pi, np.pi))
    turns, pauses, sits = [], [], []
    start = rng.uniform(2.0, 3.5)
    ramp = 1.2
    if kind == "treadmill":
        walk = _ramp(t, start, ramp)
        speed = speed + 0.03 * np.sin(2 * np.pi * t / rng.uniform(20, 40) + rng.uniform(0, 6))
        return walk, sit, speed, heading, turns, pauses, sits
    # home: bouts of walking with speed changes, ended by a turn, a pause or a sit.
    t_now, walking_from = start, start
    last_sit = -1e9
    sit_due = duration >= 45.0  # every home run of 45 s or more sits down once
    speed_knots_t, speed_knots_v = [0.0], [1.0]
    while t_now < duration - 2.0:
        bout = rng.uniform(6.0, 14.0)
        t_end = min(duration, t_now + bout)
        tk = t_now + rng.uniform(2.0, 5.0)
        while tk < t_end:
            speed_knots_t.append(tk)
            speed_knots_v.append(rng.uniform(0.8, 1.2))
            tk += rng.uniform(4.0, 8.0)
        if t_end >= duration - 2.0:
            t_now = t_end
            break
        r = rng.uniform()
        force_sit = sit_due and t_end > 0.35 * duration and duration - t_end >= 18.0
        if r < 0.55 and not force_sit:
            ang = rng.choice([-1.0, 1.0]) * rng.uniform(np.pi / 2, np.pi)
            dur = rng.uniform(1.5, 2.3)
            turns.append([float(t_end), float(ang), float(dur)])
            heading = heading + ang * _ramp(t, t_end, dur)
            speed = speed * (1.0 - 0.3 * _window(t, t_end - 0.5, t_end + dur + 0.5, 0.8))
            t_now = t_end + dur
            continue
        walk = walk + _window(t, walking_from, t_end + ramp, ramp)
        if not force_sit and (r < 0.85 or t_end - last_sit < 60.0 or duration - t_end < 25.0):
            dur = rng.uniform(4.0, 5.5)
            pauses.append([float(t_end), float(dur)])
            if rng.uniform() < 0.5:  # turn on the spot while paused
                ang = rng.choice([-1.0, 1.0]) * rng.uniform(np.pi / 2, np.pi)
                tdur = rng.uniform(1.5, 2.3)
                t_turn = t_end + ramp + 0.3
                turns.append([float(t_turn), float(ang), float(tdur)])
                heading = heading + ang * _ramp(t, t_turn, tdur)
                dur = max(dur, ramp + tdur + 1.0)
        else:
            hold = rng.uniform(5.0, 10.0)
            dur = hold + 2 * 1.8 + 1.0
            sits.append([float(t_end + ramp), float(dur - ramp)])
            sit = sit + _window(t, t_end + ramp, t_end + ramp + 2 * 1.8 + hold, 1.8)
            last_sit = t_end
            sit_due = False
        t_now = t_end + ramp + dur
        walking_from = t_now
    walk = walk + _window(t, walking_from, max(t[-1], duration + 10.0), ramp)
    levels = np.interp(t, speed_knots_t, speed_knots_v, right=speed_knots_v[-1])
    # smooth the level changes with a 2 s moving average applied twice (C1 knots -> smooth)
    k = int(2.0 * CONTROL_RATE_HZ)
    ker = np.ones(k) / k
    for _ in range(2):
        levels = np.convolve(np.pad(levels, (k // 2, k - 1 - k // 2), mode="edge"), ker, mode="valid")
    return np.clip(walk, 0, 1), np.clip(sit, 0, 1), speed * levels, heading, turns, pauses, sits


_CAL_MOVES: tuple[tuple[str, float], ...] = (
    ("hip_knee_flexion_swings", 8.0), ("hip_abduction", 7.0), ("hip_rotation_knee_bent", 8.0),
    ("hip_circles", 8.0), ("knee_swings", 7.0), ("ankle_circles", 6.0),
)


def _calibration_move(name: str, u: np.ndarray, reps: float) -> dict[str, np.ndarray]:
    """Angle deltas (deg) of the moving leg over move-time fraction ``u`` in [0, 1]."""
    hold = smootherstep(u / 0.12) * (1.0 - smootherstep((u - 0.88) / 0.12))
    inner = smootherstep((u - 0.12) / 0.12) * (1.0 - smootherstep((u - 0.76) / 0.12))
    th = 2 * np.pi * reps * np.clip((u - 0.12) / 0.76, 0.0, 1.0)
    z = np.zeros_like(u)
    d = {k: z.copy() for k in ("thigh",) + _DOFS[1:]}
    if name == "hip_knee_flexion_swings":
        d["thigh"] = hold * 8.0 + inner * 28.0 * np.sin(th)
        d["knee_flexion"] = hold * 10.0 + inner * 22.0 * (1 - np.cos(th)) / 2
    elif name == "hip_abduction":
        d["hip_adduction"] = -inner * 22.0 * (1 - np.cos(th)) / 2
        d["knee_flexion"] = hold * 3.0
    elif name == "hip_rotation_knee_bent":
        d["thigh"] = hold * 45.0
        d["knee_flexion"] = hold * 78.0
        d["hip_rotation"] = inner * 22.0 * np.sin(th)
    elif name == "hip_circles":
        d["thigh"] = hold * 18.0 + inner * 16.0 * np.sin(th)
        d["hip_adduction"] = -hold * 10.0 + inner * 10.0 * np.cos(th)
        d["knee_flexion"] = hold * 15.0
    elif name == "knee_swings":
        d["thigh"] = hold * 40.0
        d["knee_flexion"] = hold * 45.0 + inner * 35.0 * np.sin(th)
    elif name == "ankle_circles":
        d["thigh"] = hold * 30.0
        d["knee_flexion"] = hold * 45.0
        d["ankle_dorsiflexion"] = inner * 17.0 * np.sin(th)
        d["ankle_inversion"] = inner * 12.0 * np.cos(th)
    else:  # pragma: no cover - the table above is the only caller
        raise ValueError(name)
    return d


def make_motion(kind: str, duration_s: float, subject: Subject, rng: np.random.Generator) -> Motion:
    """Generate the channels of one motion for ``subject`` (deterministic given ``rng``)."""
    if kind not in KINDS:
        raise ValueError(f"unknown motion kind {kind!r}; choose one of {', '.join(KINDS)}")
    t = np.arange(-1.0, duration_s + 1.0 + 1e-9, 1.0 / CONTROL_RATE_HZ)
    ch = np.zeros((len(t), len(CHANNELS)))
    stride_s = rng.uniform(1.0, 1.2)
    n_strides = int(duration_s / stride_s * 1.5) + 10
    gait = _Gait(rng, n_strides)
    stand = {s: _standing_pose(rng) for s in ("r", "l")}
    tilt_static = np.degrees(subject.pelvic_tilt_rad)
    motion_extra: dict = {}

    if kind in ("treadmill", "home"):
        walk, sit, speed, heading, turns, pauses, sits = _walking_schedule(kind, duration_s, rng, t)
        cadence = walk * (speed ** 0.4) / stride_s
        phase_r = np.concatenate([[0.0], np.cumsum(0.5 * (cadence[1:] + cadence[:-1]) * np.diff(t))])
        phase_r += rng.uniform(0.0, 1.0)
        phases = {"r": phase_r, "l": phase_r + 0.5}
        amp = speed ** 0.6
        tilt = tilt_static + walk * 1.5 * np.cos(4 * np.pi * phase_r) - sit * 14.0
        for side in ("r", "l"):
            gv = {k: gait.curve(k, phases[side], amp) for k in _GAIT_SHAPES}
            vals = {}
            for k in gv:
                sit_v = _SIT_POSE[k] + (stand[side][k] if k != "thigh" else 0.0)
                vals[k] = (1 - walk) * ((1 - sit) * stand[side][k] + sit * sit_v) + walk * gv[k]
            _set_leg(ch, side, vals, tilt)
        ch[:, _IDX["pitch"]] = -np.radians(tilt)
        ch[:, _IDX["roll"]] = np.radians(walk * 3.5 * np.sin(2 * np.pi * phase_r + 0.3))
        ch[:, _IDX["yaw"]] = heading + np.radians(walk * 4.0 * np.sin(2 * np.pi * phase_r - 1.2))
        stride_len = gait.stride_length_m(subject)
        speed_nom = stride_len / stride_s
        sway = 0.015 * walk * np.sin(2 * np.pi * phase_r)
        fwd = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
        lat = np.stack([np.cos(heading), np.sin(heading)], axis=1)
        if kind == "treadmill":
            bob = 0.01 * walk * np.cos(4 * np.pi * phase_r)
            xy = fwd * bob[:, None] + lat * sway[:, None]
        else:
            vel = fwd * (walk * speed * speed_nom)[:, None]
            steps = 0.5 * (vel[1:] + vel[:-1]) * np.diff(t)[:, None]
            xy = np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)])
            xy = xy + lat * sway[:, None]
        ch[:, _IDX["px"]] = xy[:, 0]
        ch[:, _IDX["py"]] = xy[:, 1]
        strikes = {s: _heel_strikes(t, phases[s], walk) for s in ("r", "l")}
        activity = {"r": walk, "l": walk}
        motion_extra = dict(turns=turns, pauses=pauses, sits=sits, walk_speed_m_s=float(speed_nom))
    else:
        phases = {"r": np.zeros_like(t), "l": np.zeros_like(t)}
        activity = {"r": np.zeros_like(t), "l": np.zeros_like(t)}
        strikes = {"r": np.zeros(0), "l": np.zeros(0)}
        nominal = 3.0 + 2 * sum(d + 1.5 for _, d in _CAL_MOVES)
        scale = max(0.3, (duration_s - 2.0) / (nominal - 2.0 + 1e-9))
        deltas = {s: {k: np.zeros_like(t) for k in stand[s]} for s in ("r", "l")}
        moves = []
        t_now = rng.uniform(2.5, 3.5) * min(1.0, scale)
        for side in ("r", "l"):
            for name, dur in _CAL_MOVES:
                d = dur * scale
                reps = 3.0 if name not in ("hip_circles", "ankle_circles") else 2.0
                u = np.clip((t - t_now) / d, 0.0, 1.0)
                for k, v in _calibration_move(name, u, reps).items():
                    deltas[side][k] += v
                inside = (t >= t_now) & (t < t_now + d)
                phases[side][inside] = reps * np.clip((u[inside] - 0.12) / 0.76, 0.0, 1.0)
                activity[side] += 0.6 * _window(t, t_now, t_now + d, 0.25 * d)
                moves.append([name, side, float(t_now), float(d)])
                t_now += d + 1.5 * scale
        for side in ("r", "l"):
            _set_leg(ch, side, {k: stand[side][k] + deltas[side][k] for k in stand[side]},
                     np.full_like(t, tilt_static))
        ch[:, _IDX["pitch"]] = -subject.pelvic_tilt_rad
        ch[:, _IDX["yaw"]] = rng.uniform(-np.pi, np.pi)
        motion_extra = dict(moves=moves)

    ch[:, _IDX["pz"]] = _pelvis_height(subject, ch)
    _soft_tissue(rng, t, phases, activity, strikes, ch)
    spline = make_interp_spline(t, ch, k=5)
    log.debug("motion %s: %d control points, %d channels", kind, len(t), len(CHANNELS))
    return Motion(kind, float(duration_s), spline, heel_strikes={k: v.tolist() for k, v in strikes.items()},
                  stride_s=float(stride_s), **motion_extra)


def pelvis_motion(motion_ch: tuple[np.ndarray, np.ndarray, np.ndarray]):
    """Pelvis orientation Rz(yaw) Rx(pitch) Ry(roll) with derivatives, from channel arrays (val, d1, d2)."""
    c0, c1, c2 = motion_ch
    return chain(*(elementary(ax, c0[:, _IDX[n]], c1[:, _IDX[n]], c2[:, _IDX[n]])
                   for ax, n in ((2, "yaw"), (0, "pitch"), (1, "roll"))))


__all__ = [
    "CHANNELS", "CONTROL_RATE_HZ", "KINDS", "Motion", "angle_slice", "make_motion", "pelvis_motion",
    "smootherstep",
]
