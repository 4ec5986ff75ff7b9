"""Synthetic seven-IMU Xbus captures with faults placed exactly where a test wants them.

Every port streams MTData2 (PacketCounter, SampleTimeFine, float32 acc/gyr, StatusWord) at
``rate_hz``. The signal of port ``k`` at sample ``n`` is deterministic (:func:`signal`), so a test can
check that every sample it received carries exactly the values that were sent ("the rest of the
data intact"). Times are host monotonic ns, one record per sample.

Fault kinds (``Fault.kind``), applied to one port from sample ``at`` for ``count`` samples:

* ``nan`` / ``inf``: acc x becomes NaN / +inf;
* ``saturate``: StatusWord clip bits set (ClipAccX, ClippingDetected);
* ``truncate``: each message is cut to half its length (the rest of the record is lost);
* ``garbage``: ``count`` random bytes inserted before sample ``at``;
* ``reboot``: from ``at`` on, counter and SampleTimeFine restart near 0 and a WakeUp precedes the
  first sample (a device that restarted and, unacknowledged, went back to measuring);
* ``clockjump``: from ``at`` on, SampleTimeFine leaps forward by ``count`` seconds (counter does not).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from pathlib import Path

from kinestream.capture import CaptureWriter
from kinestream.conventions import SEGMENTS
from kinestream.drivers.xbus import MID_WAKEUP, encode_message, encode_mtdata2

#: StatusWord with ClipAccX (bit 8) and ClippingDetected (bit 19).
STATUS_CLIPPED = (1 << 8) | (1 << 19)


@dataclass(frozen=True)
class Fault:
    segment: str
    kind: str
    at: int
    count: int = 1


def signal(port: int, n: int) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Specific force (m/s², ~gravity on z) and angular rate (rad/s) of port ``port`` at sample ``n``.

    Values are exact in float32 (multiples of 1/64 and 1/1024), so decoded samples compare equal.
    The gyro y value carries ``n % 8192`` (:func:`sample_index` reads it back) and acc y the port.
    """
    ph = (n % 200) / 200.0 * 2.0 * math.pi
    acc = (round(math.sin(ph + port) * 64) / 64, port / 8, 9.8125)
    gyr = (round(math.sin(2 * ph) * 1024) / 1024, (n % 8192) / 1024, -round(math.cos(ph) * 1024) / 1024)
    return acc, gyr


def sample_index(gyr) -> int:
    """The sample number ``n`` (mod 8192) carried in a decoded gyro vector from :func:`signal`."""
    return int(round(float(gyr[1]) * 1024))


def write_capture(path: Path, seconds: float, faults: list[Fault] = (), rate_hz: int = 200,
                  segments: tuple[str, ...] = SEGMENTS, seed: int = 0) -> Path:
    """Write ``path`` (.kcap, Xbus ports in ``segments`` order) of ``seconds`` s with ``faults``."""
    rng = random.Random(seed)
    n_samples = int(round(seconds * rate_hz))
    ports = [{"index": i, "segment": s, "protocol": "xbus", "baud": 921600} for i, s in enumerate(segments)]
    period_ns = 1_000_000_000 // rate_hz
    ticks = 10_000 // rate_hz
    by_port: dict[int, list[Fault]] = {}
    for f in faults:
        by_port.setdefault(segments.index(f.segment), []).append(f)
    with CaptureWriter(path, ports, {"software": "faultgen"}) as w:
        for n in range(n_samples):
            for k in range(len(segments)):
                counter, stf, status = n + 100 * k, 5_000 + n * ticks + 777 * k, 0
                acc, gyr = signal(k, n)
                prefix, cut = b"", False
                for f in by_port.get(k, ()):
                    active = f.at <= n < f.at + f.count
                    if f.kind == "nan" and active:
                        acc = (math.nan, acc[1], acc[2])
                    elif f.kind == "inf" and active:
                        acc = (math.inf, acc[1], acc[2])
                    elif f.kind == "saturate" and active:
                        status = STATUS_CLIPPED
                    elif f.kind == "truncate" and active:
                        cut = True
                    elif f.kind == "garbage" and n == f.at:
                        prefix += bytes(rng.randrange(256) for _ in range(f.count))
                    elif f.kind == "reboot" and n >= f.at:
                        counter, stf = n - f.at, 12 + (n - f.at) * ticks
                        if n == f.at:
                            prefix += encode_message(MID_WAKEUP)
                    elif f.kind == "clockjump" and n >= f.at:
                        stf += f.count * 10_000
                msg = encode_mtdata2(counter, stf, acc, gyr, status)
                if cut:
                    msg = msg[: len(msg) // 2]
                w.write(1_000_000_000 + n * period_ns + 1000 * k, k, prefix + msg)
    return path


def cut_port(src: Path, dst: Path, segment: str, t0_s: float, t1_s: float) -> Path:
    """Copy capture ``src`` to ``dst`` without the records of ``segment``'s port whose host time is in
    ``[t0_s, t1_s)`` s after the first record: the sensor is out for that span (cut mid-message at
    both ends, as when a cable is pulled)."""
    from kinestream.capture import CaptureReader

    reader = CaptureReader(src)
    port = next(p["index"] for p in reader.ports if p.get("segment") == segment)
    extra = {k: v for k, v in reader.manifest.items() if k not in ("format", "ports")}
    first = None
    with CaptureWriter(dst, reader.ports, extra) as w:
        for rec in reader:
            first = rec.host_ns if first is None else first
            t = (rec.host_ns - first) / 1e9
            if rec.port == port and t0_s <= t < t1_s:
                continue
            w.write(rec.host_ns, rec.port, rec.data)
    return dst
