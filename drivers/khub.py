"""khub multi-IMU hub link: COBS framing, frame codec and an incremental sample parser.

Pure and incremental: nothing here does I/O. Wire format (protocols.md §2): each frame is
COBS-encoded and terminated by one 0x00 byte. A decoded frame is 44 bytes, little-endian::

    u8 version (1) | u8 type (1 = IMU sample) | u8 sensor index | u8 flags (bit 0 saturated)
    u32 sequence number (per sensor, wraps) | u64 hub timestamp, µs (one clock for every sensor)
    3 × f32 specific force, m/s², sensor frame | 3 × f32 angular rate, rad/s, sensor frame
    u32 CRC-32 (zlib / IEEE) of bytes 0-39

:class:`KhubParser` turns bytes into :class:`~kinestream.records.ImuSample` with ``t_device_s`` on
the hub clock (seconds since the first frame of the stream, shared by all sensors) and ``t_s`` NaN
(filled by :mod:`kinestream.drivers.timealign`).
"""

from __future__ import annotations

import logging
import math
import struct
import zlib
from dataclasses import dataclass

import numpy as np

from kinestream.drivers.sample_stats import SampleStats
from kinestream.records import ImuSample, SampleFlag

log = logging.getLogger(__name__)

VERSION = 1
TYPE_IMU = 1
FRAME_FLAG_SATURATED = 0x01
_FRAME = struct.Struct("<BBBBIQ3f3f")
_CRC = struct.Struct("<I")
FRAME_BYTES = _FRAME.size + _CRC.size  # 44
#: COBS adds exactly one byte to a block shorter than 254 bytes: every encoded frame is 45 bytes.
ENCODED_BYTES = FRAME_BYTES + 1
#: Longest encoded frame accepted between two delimiters; longer runs are garbage.
MAX_ENCODED = 256


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data`` (no zero bytes in the result; the 0x00 delimiter is not appended)."""
    out = bytearray()
    block = bytearray()
    for byte in data:
        if byte == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(byte)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes | None:
    """Decode one COBS block (without its 0x00 delimiter); None when it is not valid COBS."""
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        if code == 0:
            return None
        end = i + code
        if end > n:
            return None
        block = data[i + 1 : end]
        if 0 in block:
            return None
        out += block
        i = end
        if code != 255 and i < n:
            out.append(0)
    return bytes(out)


def encode_frame(
    sensor: int,
    seq: int,
    hub_us: int,
    acc,
    gyr,
    flags: int = 0,
    version: int = VERSION,
    type_: int = TYPE_IMU,
) -> bytes:
    """A complete wire frame: COBS(44-byte frame with CRC) + 0x00.

    Args:
        sensor: sensor index 0-255.
        seq: per-sensor sequence number (taken modulo 2**32).
        hub_us: hub timestamp, µs (taken modulo 2**64).
        acc: specific force, sensor frame, (3,) m/s².
        gyr: angular rate, sensor frame, (3,) rad/s.
        flags: bit 0 = sensor saturated.
    """
    body = _FRAME.pack(
        version & 0xFF, type_ & 0xFF, sensor & 0xFF, flags & 0xFF, int(seq) & 0xFFFFFFFF,
        int(hub_us) & 0xFFFFFFFFFFFFFFFF, *(float(v) for v in acc), *(float(v) for v in gyr),
    )
    return cobs_encode(body + _CRC.pack(zlib.crc32(body))) + b"\x00"


#: Counters of one hub sensor.
KhubSensorStats = SampleStats


@dataclass
class KhubStats:
    """Link-level counters of one :class:`KhubParser`."""

    frames: int = 0  #: valid IMU frames
    bytes_in: int = 0
    dropped_bytes: int = 0  #: bytes of rejected frames and garbage
    bad_crc: int = 0
    bad_length: int = 0  #: not valid COBS, or decoded length != 44
    bad_version: int = 0
    other_types: int = 0  #: valid frames of other types, skipped
    unknown_sensors: int = 0  #: valid IMU frames from a sensor index not in the map


class _SensorState:
    __slots__ = ("last_raw", "seq", "stats")

    def __init__(self) -> None:
        self.last_raw: int | None = None
        self.seq = 0
        self.stats = KhubSensorStats()


class KhubParser:
    """Incremental khub parser: ``feed(bytes) -> list[ImuSample]``.

    Args:
        sensors: sensor index -> segment name (indices missing from the map are counted in
            ``stats.unknown_sensors`` and dropped).
        stale_window: a sequence step backwards by at most this many samples is a stale repeat
            (DUPLICATE); a larger step backwards is a sensor restart (CLOCK_JUMP).

    ``t_device_s`` is the hub timestamp in seconds since the first valid frame (any sensor); ``seq`` the
    per-sensor unwrapped sequence number. A hub timestamp that runs backwards by more than one second
    is a hub restart: the hub clock origin is moved so that time stays monotonic and every sensor's
    next sample gets CLOCK_JUMP.
    """

    def __init__(self, sensors: dict[int, str], stale_window: int = 64) -> None:
        self.sensors = {int(k): v for k, v in sensors.items()}
        self.stats = KhubStats()
        self._state = {i: _SensorState() for i in self.sensors}
        self._buf = bytearray()
        self._stale = int(stale_window)
        self._hub_origin_us: int | None = None
        self._hub_last_us: int | None = None
        self._hub_shift_us = 0  # added after a hub restart to keep t_device_s monotonic
        self._jump_pending: set[int] = set()

    def sensor_stats(self, index: int) -> KhubSensorStats:
        return self._state[index].stats

    def feed(self, data: bytes) -> list[ImuSample]:
        """Add bytes (any chunking); return the samples of every frame they complete."""
        st = self.stats
        st.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[ImuSample] = []
        pos = 0
        while True:
            end = buf.find(0, pos)
            if end < 0:
                if len(buf) - pos > MAX_ENCODED:
                    # No delimiter for too long: garbage; keep only what could still end as a frame.
                    st.dropped_bytes += len(buf) - pos - ENCODED_BYTES
                    st.bad_length += 1
                    pos = len(buf) - ENCODED_BYTES
                break
            chunk = bytes(buf[pos:end])
            pos = end + 1
            if not chunk:  # a delimiter with no frame before it
                st.dropped_bytes += 1
                continue
            sample = self._frame(chunk)
            if sample is not None:
                out.append(sample)
        del buf[:pos]
        return out

    def flush(self) -> list[ImuSample]:
        """End of stream: the bytes after the last delimiter can no longer form a frame."""
        st = self.stats
        if self._buf:
            tail = bytes(self._buf)
            self._buf.clear()
            if len(tail) >= ENCODED_BYTES:
                sample = self._frame(tail)
                return [sample] if sample is not None else []
            st.dropped_bytes += len(tail)
            st.bad_length += 1
        return []

    def _frame(self, encoded: bytes) -> ImuSample | None:
        st = self.stats
        if len(encoded) > ENCODED_BYTES:
            # Garbage (or a lost delimiter) before a frame: an encoded frame is exactly 45 bytes, so
            # try the tail before giving up on the whole run.
            tail = encoded[-ENCODED_BYTES:]
            frame = cobs_decode(tail)
            if frame is not None and len(frame) == FRAME_BYTES and zlib.crc32(frame[:40]) == \
                    _CRC.unpack_from(frame, 40)[0]:
                st.dropped_bytes += len(encoded) - ENCODED_BYTES
                st.bad_length += 1
                encoded = tail
        frame = cobs_decode(encoded) if len(encoded) <= MAX_ENCODED else None
        if frame is None or len(frame) != FRAME_BYTES:
            st.bad_length += 1
            st.dropped_bytes += len(encoded) + 1
            return None
        if zlib.crc32(frame[:40]) != _CRC.unpack_from(frame, 40)[0]:
            st.bad_crc += 1
            st.dropped_bytes += len(encoded) + 1
            return None
        version, type_, sensor, flags, seq_raw, hub_us, ax, ay, az, gx, gy, gz = _FRAME.unpack_from(frame)
        if version != VERSION:
            st.bad_version += 1
            st.dropped_bytes += len(encoded) + 1
            return None
        if type_ != TYPE_IMU:
            st.other_types += 1
            return None
        state = self._state.get(sensor)
        if state is None:
            st.unknown_sensors += 1
            return None
        st.frames += 1
        t_device_s = self._hub_time(hub_us)
        sflags = self._advance(sensor, state, seq_raw)
        if sensor in self._jump_pending:
            self._jump_pending.discard(sensor)
            if not sflags & SampleFlag.CLOCK_JUMP:
                sflags |= SampleFlag.CLOCK_JUMP
                state.stats.clock_jumps += 1
        acc = np.array((ax, ay, az))
        gyr = np.array((gx, gy, gz))
        if not (math.isfinite(ax + ay + az) and math.isfinite(gx + gy + gz)):
            sflags |= SampleFlag.INVALID
            state.stats.invalid += 1
        if flags & FRAME_FLAG_SATURATED:
            sflags |= SampleFlag.SATURATED
            state.stats.saturated += 1
        state.stats.samples += 1
        return ImuSample(self.sensors[sensor], t_device_s, math.nan, acc, gyr, state.seq, sflags)

    def _hub_time(self, hub_us: int) -> float:
        if self._hub_origin_us is None:
            self._hub_origin_us = hub_us
        elif hub_us + 1_000_000 < self._hub_last_us:
            # Hub restarted: continue the time line just after the last timestamp.
            log.warning("khub: hub clock ran backwards (%d -> %d us); treating as a hub restart",
                        self._hub_last_us, hub_us)
            self._hub_shift_us += self._hub_last_us - hub_us + 1
            self._jump_pending = set(self._state)
            for state in self._state.values():
                state.last_raw = None
        self._hub_last_us = hub_us
        return (hub_us + self._hub_shift_us - self._hub_origin_us) * 1e-6

    def _advance(self, sensor: int, state: _SensorState, raw: int) -> SampleFlag:
        s = state.stats
        if state.last_raw is None:
            if state.stats.samples:  # restart after a hub reboot: keep seq monotonic
                state.seq += 1
            state.last_raw = raw
            return SampleFlag.NONE
        d = (raw - state.last_raw) & 0xFFFFFFFF
        if d == 0 or d >= 0x1_0000_0000 - self._stale:
            s.duplicates += 1
            return SampleFlag.DUPLICATE
        state.last_raw = raw
        if d >= 0x8000_0000:
            s.clock_jumps += 1
            log.warning("khub: sensor %d sequence restarted; continuing the unwrapped count", sensor)
            state.seq += 1
            return SampleFlag.CLOCK_JUMP
        state.seq += d
        if d > 1:
            s.counter_gaps += d - 1
            s.gap_events += 1
            return SampleFlag.GAP_BEFORE
        return SampleFlag.NONE

    def counters(self, index: int) -> dict[str, int]:
        """Counters of one sensor, plus the link counters (shared by every sensor of the hub)."""
        s, l = self._state[index].stats, self.stats
        return {
            **s.as_dict(),
            "link_frames": l.frames,
            "bytes": l.bytes_in,
            "dropped_bytes": l.dropped_bytes,
            "bad_checksums": l.bad_crc,
            "bad_length": l.bad_length,
            "bad_version": l.bad_version,
            "other_types": l.other_types,
            "unknown_sensors": l.unknown_sensors,
        }
