"""IMU error model and device clocks.

Measurement model per device (sensor frame, SI units):

    acc = clip((1 + s_a) * f + b_a(t) + n_a),  gyr = clip((1 + s_g) * w + b_g(t) + n_g)

with ``f`` the true specific force (m/s²), ``w`` the true angular rate (rad/s), per-axis scale
errors ``s``, biases ``b(t) = b0 + random walk``, white noise ``n`` and saturation at the full-scale
range. Defaults are of the order of a consumer-grade MEMS module (MTi-1 class).

Clocks: the pelvis device clock is the time base. Each other Xbus device runs off its own crystal
(drift up to ±30 ppm) and starts streaming at its own time; its samples fall on its own 10 kHz
SampleTimeFine tick grid. A hub (khub) stamps all sensors with one µs clock.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class SensorSpec:
    """Nominal error magnitudes (one-sigma unless said otherwise).

    Attributes:
        acc_noise_density: accelerometer white noise, m/s²/√Hz.
        gyr_noise_density: gyroscope white noise, rad/s/√Hz.
        acc_bias_sigma: initial accelerometer bias per axis, m/s² (truncated at 2 sigma).
        gyr_bias_sigma: initial gyroscope bias per axis, rad/s (truncated at 3 sigma).
        acc_bias_rw: accelerometer bias random walk, m/s²/√s.
        gyr_bias_rw: gyroscope bias random walk, rad/s/√s.
        acc_scale_sigma: accelerometer scale-factor error per axis, fraction (truncated at 2 sigma).
        gyr_scale_sigma: gyroscope scale-factor error per axis, fraction (truncated at 2 sigma).
        acc_range: accelerometer full scale, ± m/s².
        gyr_range: gyroscope full scale, ± rad/s.
        clock_drift_ppm: maximum device clock drift relative to the pelvis device, ppm (uniform).
    """

    acc_noise_density: float = 1.18e-3
    gyr_noise_density: float = 1.22e-4
    acc_bias_sigma: float = 0.015
    gyr_bias_sigma: float = 3.5e-3
    acc_bias_rw: float = 2e-4
    gyr_bias_rw: float = 3e-5
    acc_scale_sigma: float = 1e-3
    gyr_scale_sigma: float = 3e-3
    acc_range: float = 16 * 9.80665
    gyr_range: float = np.radians(2000.0)
    clock_drift_ppm: float = 30.0


@dataclass(frozen=True)
class DeviceErrors:
    """Drawn error parameters of one device (see :class:`SensorSpec` for units)."""

    acc_bias0: np.ndarray
    gyr_bias0: np.ndarray
    acc_scale: np.ndarray
    gyr_scale: np.ndarray
    acc_noise_sigma: float  #: per-sample white-noise sigma at this rate, m/s²
    gyr_noise_sigma: float  #: per-sample white-noise sigma at this rate, rad/s
    acc_bias_rw: float
    gyr_bias_rw: float

    def as_dict(self) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else float(v)) for k, v in asdict(self).items()}


def _trunc_normal(rng: np.random.Generator, sigma: float, k: float, size: int) -> np.ndarray:
    return np.clip(rng.normal(0.0, sigma, size), -k * sigma, k * sigma)


def draw_errors(rng: np.random.Generator, spec: SensorSpec, rate_hz: float, noise: bool) -> DeviceErrors:
    """Draw one device's error parameters; with ``noise=False`` the device is ideal (all zero).

    The random draws happen either way, so switching noise off does not change anything else
    that is drawn from ``rng`` afterwards.
    """
    vals = dict(
        acc_bias0=_trunc_normal(rng, spec.acc_bias_sigma, 2.0, 3),
        gyr_bias0=_trunc_normal(rng, spec.gyr_bias_sigma, 3.0, 3),
        acc_scale=_trunc_normal(rng, spec.acc_scale_sigma, 2.0, 3),
        gyr_scale=_trunc_normal(rng, spec.gyr_scale_sigma, 2.0, 3),
    )
    if not noise:
        vals = {k: np.zeros(3) for k in vals}
    f = 1.0 if noise else 0.0
    return DeviceErrors(
        **vals,
        acc_noise_sigma=f * spec.acc_noise_density * np.sqrt(rate_hz),
        gyr_noise_sigma=f * spec.gyr_noise_density * np.sqrt(rate_hz),
        acc_bias_rw=f * spec.acc_bias_rw,
        gyr_bias_rw=f * spec.gyr_bias_rw,
    )


def measure(
    rng: np.random.Generator, err: DeviceErrors, spec: SensorSpec, t_s: np.ndarray,
    f_true: np.ndarray, w_true: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Apply the error model to true signals (N, 3).

    Returns:
        acc (N, 3) m/s², gyr (N, 3) rad/s, acc bias (N, 3), gyr bias (N, 3), and a clip mask
        (N,) uint8 with bits 0-2 = accelerometer x/y/z saturated, bits 3-5 = gyroscope x/y/z.
    """
    n = len(t_s)
    dt = np.diff(t_s, prepend=t_s[0])[:, None]
    walk = rng.standard_normal((2, n, 3))
    noise = rng.standard_normal((2, n, 3))
    b_a = err.acc_bias0 + np.cumsum(walk[0] * err.acc_bias_rw * np.sqrt(dt), axis=0)
    b_g = err.gyr_bias0 + np.cumsum(walk[1] * err.gyr_bias_rw * np.sqrt(dt), axis=0)
    acc = (1.0 + err.acc_scale) * f_true + b_a + err.acc_noise_sigma * noise[0]
    gyr = (1.0 + err.gyr_scale) * w_true + b_g + err.gyr_noise_sigma * noise[1]
    clip_a = np.abs(acc) > spec.acc_range
    clip_g = np.abs(gyr) > spec.gyr_range
    acc = np.clip(acc, -spec.acc_range, spec.acc_range)
    gyr = np.clip(gyr, -spec.gyr_range, spec.gyr_range)
    bits = (clip_a * np.array([1, 2, 4])).sum(1) + (clip_g * np.array([8, 16, 32])).sum(1)
    return acc, gyr, b_a, b_g, bits.astype(np.uint8)


@dataclass(frozen=True)
class DeviceClock:
    """How one device's samples map to the pelvis clock.

    Sample n is taken at device time ``t_device = ticks(n) / tick_hz`` and at pelvis-clock time
    ``start_s + t_device / (1 + drift_ppm * 1e-6)``.

    Attributes:
        tick_hz: device timestamp resolution (10 kHz SampleTimeFine, 1 MHz hub clock).
        rate_hz: nominal sample rate, Hz.
        start_s: pelvis-clock time of the device's first sample, s.
        drift_ppm: device clock rate error relative to the pelvis device, ppm.
        tick_origin: device timestamp (ticks) of the first sample.
        counter_origin: packet counter / sequence number of the first sample.
    """

    tick_hz: float
    rate_hz: float
    start_s: float
    drift_ppm: float
    tick_origin: int
    counter_origin: int

    def ticks(self, n: np.ndarray) -> np.ndarray:
        """Device timestamp of sample ``n`` in ticks since the first sample (integer grid)."""
        return np.round(np.asarray(n) * (self.tick_hz / self.rate_hz)).astype(np.int64)

    def device_time(self, n: np.ndarray) -> np.ndarray:
        """Device clock of sample ``n``, s since the device's first sample."""
        return self.ticks(n) / self.tick_hz

    def pelvis_time(self, t_device_s: np.ndarray) -> np.ndarray:
        return self.start_s + t_device_s / (1.0 + self.drift_ppm * 1e-6)

    def as_dict(self) -> dict:
        return asdict(self)


def draw_clocks(
    rng: np.random.Generator, segments: tuple[str, ...], protocol: str, rate_hz: float, spec: SensorSpec,
) -> dict[str, DeviceClock]:
    """Device clocks for every segment (the first segment, the pelvis, is the time base)."""
    clocks = {}
    for i, seg in enumerate(segments):
        if protocol == "khub":
            # one hub clock; the hub reads its sensors one after another, 40 µs apart.
            start = i * 40e-6
            clocks[seg] = DeviceClock(1e6, rate_hz, start, 0.0, int(rng.integers(0, 2**31)) if i == 0 else 0,
                                      int(rng.integers(0, 2**32)))
        else:
            start = 0.0 if i == 0 else float(rng.uniform(-0.02, 0.06))
            drift = 0.0 if i == 0 else float(rng.uniform(-spec.clock_drift_ppm, spec.clock_drift_ppm))
            clocks[seg] = DeviceClock(1e4, rate_hz, start, drift, int(rng.integers(0, 2**32)),
                                      int(rng.integers(0, 2**16)))
    if protocol == "khub":
        # every sensor shares the hub's timestamp origin
        origin = clocks[segments[0]].tick_origin
        clocks = {
            seg: DeviceClock(c.tick_hz, c.rate_hz, c.start_s, 0.0, origin + int(round(c.start_s * 1e6)),
                             c.counter_origin)
            for seg, c in clocks.items()
        }
    return clocks


__all__ = ["DeviceClock", "DeviceErrors", "SensorSpec", "draw_clocks", "draw_errors", "measure"]
