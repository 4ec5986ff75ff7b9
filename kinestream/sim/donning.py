"""Doffing and donning: two simulated recordings of one subject joined by a period off the body.

:func:`remount_recording` builds one continuous sample stream (a :class:`kinestream.sources.Recording`)
from a first recording, a pause of ``still_s`` seconds, and a second recording, typically the same
subject with other mountings (``simulate(..., mounting_seed=...)``). In the pause each sensor is
taken off (turned over ``handling_s`` from its last orientation on the body to a random one on a
table), lies still, and is strapped on again (turned to its first orientation of the second
recording). The turns are smootherstep rotations about a fixed axis, so the gyroscopes measure
them as a real handling would (an orientation filter tracks them); the accelerometers see gravity
only (the small accelerations of carrying a sensor are left out). Bias plus white noise on both.
Device counters and clocks run on through the pause; the second recording's times are shifted to
follow it. The joined truth angles are NaN during the pause.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from kinestream.conventions import GRAVITY, SEGMENTS
from kinestream.sim.recording import to_recording
from kinestream.sim.simulator import SimResult

#: Time to take a sensor off, or strap it on, s.
HANDLING_S = 2.0
#: White noise of the sensors in the pause (per sample, 1 sigma): rad/s and m/s².
STILL_GYR_NOISE_RAD_S = 0.004
STILL_ACC_NOISE_M_S2 = 0.015


@dataclass
class Remounted:
    """A joined recording and its truth.

    Attributes:
        recording: the samples (:class:`kinestream.sources.Recording`), output time base, s.
        t_s: (N,) truth times, s (pelvis samples of both recordings and of the pause).
        angles_deg: (N, 18) truth joint angles, NaN during the pause, degrees.
        still: (start, end) of the pause, s.
        second_t0_s: time offset added to the second recording, s.
    """

    recording: object
    t_s: np.ndarray
    angles_deg: np.ndarray
    still: tuple[float, float]
    second_t0_s: float


def _handling(t: np.ndarray, t0: float, dur: float, R0: Rotation, R1: Rotation,
              ) -> tuple[Rotation, np.ndarray]:
    """Orientations and body rates (rad/s) turning from R0 to R1 over [t0, t0 + dur] (smootherstep)."""
    x = np.clip((t - t0) / dur, 0.0, 1.0)
    s = x ** 3 * (x * (6.0 * x - 15.0) + 10.0)
    ds = 30.0 * x ** 2 * (x - 1.0) ** 2 / dur
    omega = (R0.inv() * R1).as_rotvec()
    return R0 * Rotation.from_rotvec(s[:, None] * omega), ds[:, None] * omega


def remount_recording(first: SimResult, second: SimResult, still_s: float, seed: int = 0,
                      handling_s: float = HANDLING_S) -> Remounted:
    """Join ``first``, a ``still_s`` pause off the body, and ``second`` (see the module docstring).

    ``still_s`` includes taking the sensors off and strapping them on (``handling_s`` each).
    """
    from kinestream.sources import Recording
    from kinestream.sources import SegmentData as SourceSegment

    if first.rate_hz != second.rate_hz:
        raise ValueError("both recordings need the same sample rate")
    if still_s < 2.0 * handling_s + 1.0:
        raise ValueError(f"still_s must be at least {2 * handling_s + 1:g} s (taking off, lying, putting on)")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xD0FF]))
    ra, rb = to_recording(first), to_recording(second)
    dt = 1.0 / first.rate_hz
    end_a = max(float(d.t_s[-1]) for d in ra.segments.values())
    t_still0 = end_a + dt
    n_still = int(round(still_s * first.rate_hz))
    t0_b = t_still0 + n_still * dt
    segments = {}
    for seg in SEGMENTS:
        a, b = ra.segments[seg], rb.segments[seg]
        t_still = a.t_s[-1] + dt * (1 + np.arange(n_still + 1))
        t_still = t_still[t_still < t0_b + b.t_s[0] - 0.5 * dt]  # (device clocks start a little apart)
        n = len(t_still)
        table = Rotation.random(random_state=rng)
        R_off, w_off = _handling(t_still, t_still0, handling_s,
                                 Rotation.from_quat(first.truth.imu_q[seg][-1], scalar_first=True), table)
        R_on, w_on = _handling(t_still, t0_b - handling_s, handling_s, table,
                               Rotation.from_quat(second.truth.imu_q[seg][0], scalar_first=True))
        on = t_still >= t0_b - handling_s
        R = Rotation.from_quat(np.where(on[:, None], R_on.as_quat(), R_off.as_quat()))
        w = np.where(on[:, None], w_on, w_off)
        b_g = first.truth.gyr_bias_rad_s[seg][-1]
        b_a = first.truth.acc_bias_m_s2[seg][-1]
        acc = R.inv().apply([0.0, 0.0, GRAVITY]) + b_a + STILL_ACC_NOISE_M_S2 * rng.standard_normal((n, 3))
        gyr = w + b_g + STILL_GYR_NOISE_RAD_S * rng.standard_normal((n, 3))
        seq_still = a.seq[-1] + 1 + np.arange(n)
        tdev_still = a.t_device_s[-1] + dt * (1 + np.arange(n))
        segments[seg] = SourceSegment(
            t_s=np.concatenate([a.t_s, t_still, b.t_s + t0_b]),
            acc_m_s2=np.concatenate([a.acc_m_s2, acc, b.acc_m_s2]),
            gyr_rad_s=np.concatenate([a.gyr_rad_s, gyr, b.gyr_rad_s]),
            flags=np.concatenate([a.flags, np.zeros(n, np.int64), b.flags]),
            seq=np.concatenate([a.seq, seq_still, b.seq + seq_still[-1] + 1 if n else b.seq + a.seq[-1] + 1]),
            t_device_s=np.concatenate([a.t_device_s, tdev_still,
                                       b.t_device_s + (tdev_still[-1] if n else a.t_device_s[-1]) + dt]),
        )
    stats = {seg: {"samples": len(segments[seg].t_s), "simulated": True} for seg in SEGMENTS}
    t_mid = t_still0 + dt * np.arange(n_still)
    t = np.concatenate([first.truth.t_s, t_mid, second.truth.t_s + t0_b])
    ang = np.concatenate([first.truth.angles_deg, np.full((n_still, 18), np.nan), second.truth.angles_deg])
    rec = Recording(segments=segments, stats=stats, path=None,
                    meta={"simulated": {"first": first.meta(), "second": second.meta(), "still_s": still_s}})
    return Remounted(rec, t, ang, (t_still0, t0_b), t0_b)


__all__ = ["Remounted", "remount_recording"]
