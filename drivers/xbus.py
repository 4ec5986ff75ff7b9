"""Xbus (Xsens MTi low-level protocol) framing, MTData2 decoding and per-port sample decoding.

Pure and incremental: nothing here does I/O. Feed bytes as they arrive, in any chunking, and get the
same messages and samples.

Message layout (protocols.md §1): ``FA | BID | MID | LEN | [LEN_EXT u16 BE] | payload | CHK``;
``LEN == 0xFF`` announces a big-endian u16 extended length. The sum of every byte from BID through
CHK is 0 modulo 256. Multi-byte fields are big-endian.

MTData2 (MID 0x36) payload: repeated ``data id u16 | size u8 | data``. The low two bits of a data id
select the number format (0 float32, 3 float64); bits 2-3 the coordinate system (ignored here, the
sensor-frame signals do not depend on it).

Layers:

* :class:`XbusParser` bytes -> :class:`XbusMessage` (resynchronises after garbage, counts what it
  dropped, never raises on bad bytes);
* :func:`decode_mtdata2` MTData2 payload -> :class:`MTData2` fields;
* :class:`XbusSampleDecoder` per port: messages -> :class:`~kinestream.records.ImuSample` with
  unwrapped PacketCounter / SampleTimeFine and sample flags. ``t_s`` is NaN: time alignment
  (:mod:`kinestream.drivers.timealign`) fills it.
"""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from kinestream.drivers.sample_stats import SampleStats
from kinestream.records import ImuSample, SampleFlag

log = logging.getLogger(__name__)

PREAMBLE = 0xFA
BID_MASTER = 0xFF
#: Largest payload accepted by the parser; a longer length field is treated as garbage.
MAX_PAYLOAD = 2048

MID_WAKEUP = 0x3E
MID_WAKEUP_ACK = 0x3F
MID_GOTO_CONFIG = 0x30
MID_GOTO_CONFIG_ACK = 0x31
MID_GOTO_MEASUREMENT = 0x10
MID_GOTO_MEASUREMENT_ACK = 0x11
MID_REQ_DID = 0x00
MID_DEVICE_ID = 0x01
MID_SET_OUTPUT_CONFIGURATION = 0xC0
MID_SET_OUTPUT_CONFIGURATION_ACK = 0xC1
MID_ERROR = 0x42
MID_MTDATA2 = 0x36

#: MTData2 data ids with the format bits cleared (``id & 0xFFF0``).
DID_PACKET_COUNTER = 0x1020
DID_SAMPLE_TIME_FINE = 0x1060
DID_ACCELERATION = 0x4020
DID_RATE_OF_TURN = 0x8020
DID_STATUS_WORD = 0xE020

FORMAT_FLOAT32 = 0x0
FORMAT_FLOAT64 = 0x3

#: SampleTimeFine tick rate, Hz (100 µs ticks).
SAMPLE_TIME_FINE_HZ = 10_000
#: StatusWord bits meaning an accelerometer or gyroscope channel clipped (Xsens XsStatusFlag:
#: ClipAccX..ClipGyrZ = bits 8-13, ClippingDetected = bit 19).
STATUS_SATURATION_MASK = 0x0000_3F00 | 0x0008_0000

_INVALID = int(SampleFlag.INVALID)
_SATURATED = int(SampleFlag.SATURATED)
_DUPLICATE = int(SampleFlag.DUPLICATE)
_GAP = int(SampleFlag.GAP_BEFORE)
_JUMP = int(SampleFlag.CLOCK_JUMP)
_NAN3 = (math.nan, math.nan, math.nan)

_U16 = struct.Struct(">H")
_U32 = struct.Struct(">I")
_VEC32 = struct.Struct(">3f")
_VEC64 = struct.Struct(">3d")


class XbusMessage(NamedTuple):
    """One checksum-valid Xbus message: message id and payload bytes (bus id in ``bid``)."""

    mid: int
    payload: bytes
    bid: int = BID_MASTER


def checksum(body: bytes) -> int:
    """The CHK byte for ``body`` = BID..last payload byte (so that the sum with CHK is 0 mod 256)."""
    return (-sum(body)) & 0xFF


def encode_message(mid: int, payload: bytes = b"", bid: int = BID_MASTER) -> bytes:
    """A complete Xbus message (preamble to checksum); payloads of 255+ bytes use extended length."""
    n = len(payload)
    if n > 0xFFFF:
        raise ValueError(f"Xbus payload of {n} bytes exceeds the extended-length limit 65535")
    if n < 0xFF:
        body = bytes((bid & 0xFF, mid & 0xFF, n)) + bytes(payload)
    else:
        body = bytes((bid & 0xFF, mid & 0xFF, 0xFF)) + _U16.pack(n) + bytes(payload)
    return bytes((PREAMBLE,)) + body + bytes((checksum(body),))


def _packet(data_id: int, data: bytes) -> bytes:
    return _U16.pack(data_id) + bytes((len(data),)) + data


def encode_mtdata2_payload(
    counter: int | None,
    sample_time_fine: int | None,
    acc,
    gyr,
    status: int | None = None,
    float64: bool = False,
) -> bytes:
    """MTData2 payload bytes; fields given as None are left out.

    Args:
        counter: PacketCounter (taken modulo 65536).
        sample_time_fine: SampleTimeFine, 100 µs ticks (taken modulo 2**32).
        acc: specific force, sensor frame, (3,) m/s² (None to omit).
        gyr: angular rate, sensor frame, (3,) rad/s (None to omit).
        status: StatusWord u32 (None to omit).
        float64: encode acc/gyr as float64 (data ids 0x4023 / 0x8023) instead of float32.
    """
    parts = []
    if counter is not None:
        parts.append(_packet(DID_PACKET_COUNTER, _U16.pack(int(counter) & 0xFFFF)))
    if sample_time_fine is not None:
        parts.append(_packet(DID_SAMPLE_TIME_FINE, _U32.pack(int(sample_time_fine) & 0xFFFFFFFF)))
    vec, fmt = (_VEC64, FORMAT_FLOAT64) if float64 else (_VEC32, FORMAT_FLOAT32)
    if acc is not None:
        parts.append(_packet(DID_ACCELERATION | fmt, vec.pack(*(float(v) for v in acc))))
    if gyr is not None:
        parts.append(_packet(DID_RATE_OF_TURN | fmt, vec.pack(*(float(v) for v in gyr))))
    if status is not None:
        parts.append(_packet(DID_STATUS_WORD, _U32.pack(int(status) & 0xFFFFFFFF)))
    return b"".join(parts)


def encode_mtdata2(
    counter: int | None,
    sample_time_fine: int | None,
    acc,
    gyr,
    status: int | None = None,
    float64: bool = False,
) -> bytes:
    """A complete MTData2 message (see :func:`encode_mtdata2_payload` for the arguments)."""
    return encode_message(
        MID_MTDATA2, encode_mtdata2_payload(counter, sample_time_fine, acc, gyr, status, float64)
    )


@dataclass
class XbusParserStats:
    """Counters of one :class:`XbusParser`."""

    messages: int = 0  #: checksum-valid messages returned
    dropped_bytes: int = 0  #: bytes discarded while resynchronising (garbage, broken messages)
    bad_checksums: int = 0  #: candidate messages rejected by their checksum
    bytes_in: int = 0  #: bytes fed


class XbusParser:
    """Incremental Xbus framer: ``feed(bytes) -> list[XbusMessage]``.

    Resynchronises on the next preamble after garbage or a bad checksum; bytes it discards are
    counted in ``stats.dropped_bytes``. A candidate with a bad checksum is rejected by skipping only
    its preamble byte, so a real message that starts inside it is still found.

    Args:
        bids: accepted bus ids (default: only 0xFF, the master id every MTi uses on a serial link).
        max_payload: longer announced payloads are treated as garbage.
    """

    def __init__(self, bids: tuple[int, ...] = (BID_MASTER,), max_payload: int = MAX_PAYLOAD) -> None:
        self._buf = bytearray()
        self._bids = frozenset(bids)
        self._max_payload = max_payload
        self.stats = XbusParserStats()

    @property
    def pending_bytes(self) -> int:
        """Bytes held back waiting for the rest of a message."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[XbusMessage]:
        """Add bytes; return every complete valid message they finish, in stream order."""
        self.stats.bytes_in += len(data)
        self._buf += data
        return self._parse(final=False)

    def flush(self) -> list[XbusMessage]:
        """End of stream: resolve what is still pending (a message can no longer be completed, so an
        unfinished candidate is garbage) and return the messages found behind it."""
        return self._parse(final=True)

    def _complete_at(self, q: int) -> bool:
        """A whole checksum-valid message starts at ``q`` in the buffer."""
        buf = self._buf
        n = len(buf)
        if n - q < 5 or buf[q + 1] not in self._bids:
            return False
        length, head = buf[q + 3], 4
        if length == 0xFF:
            if n - q < 7:
                return False
            length, head = (buf[q + 4] << 8) | buf[q + 5], 6
        end = q + head + length + 1
        return length <= self._max_payload and end <= n and not sum(buf[q + 1 : end]) & 0xFF

    def _stuck_on_garbage(self, pos: int) -> bool:
        """The incomplete candidate at ``pos`` is false if a whole valid message follows inside it."""
        buf = self._buf
        q = buf.find(PREAMBLE, pos + 1)
        while q >= 0:
            if self._complete_at(q):
                return True
            q = buf.find(PREAMBLE, q + 1)
        return False

    def _parse(self, final: bool) -> list[XbusMessage]:
        st = self.stats
        buf = self._buf
        out: list[XbusMessage] = []
        pos = 0
        n = len(buf)
        while True:
            start = buf.find(PREAMBLE, pos)
            if start < 0:
                st.dropped_bytes += n - pos
                pos = n
                break
            st.dropped_bytes += start - pos
            pos = start
            complete = True
            bid = buf[pos + 1] if n - pos >= 2 else None
            if bid is not None and bid not in self._bids:
                st.dropped_bytes += 1
                pos += 1
                continue
            if n - pos < 4:
                complete = False
            else:
                length = buf[pos + 3]
                head = 4
                if length == 0xFF:
                    if n - pos < 6:
                        complete = False
                    else:
                        length = (buf[pos + 4] << 8) | buf[pos + 5]
                        head = 6
                if complete:
                    if length > self._max_payload:
                        st.dropped_bytes += 1
                        pos += 1
                        continue
                    end = pos + head + length + 1
                    complete = end <= n
            if not complete:
                if final or self._stuck_on_garbage(pos):
                    st.dropped_bytes += 1
                    pos += 1
                    continue
                break
            if sum(buf[pos + 1 : end]) & 0xFF:
                st.bad_checksums += 1
                st.dropped_bytes += 1
                pos += 1
                continue
            out.append(XbusMessage(buf[pos + 2], bytes(buf[pos + head : end - 1]), bid))
            pos = end
        del buf[:pos]
        st.messages += len(out)
        return out


@dataclass
class MTData2:
    """Decoded MTData2 fields (None where absent).

    Attributes:
        packet_counter: u16 PacketCounter.
        sample_time_fine: u32 SampleTimeFine, 100 µs ticks.
        acc_m_s2: (3,) specific force, sensor frame, m/s².
        gyr_rad_s: (3,) angular rate, sensor frame, rad/s.
        status: u32 StatusWord.
        unknown_ids: data ids that were skipped by their size field (unknown or unsupported format).
        malformed: the payload ended inside a packet or a known packet had the wrong size.
    """

    packet_counter: int | None = None
    sample_time_fine: int | None = None
    acc_m_s2: tuple[float, float, float] | None = None
    gyr_rad_s: tuple[float, float, float] | None = None
    status: int | None = None
    unknown_ids: list[int] = field(default_factory=list)
    malformed: bool = False


def _vector(data_id: int, data: bytes) -> tuple[float, float, float] | None:
    fmt = data_id & 0x3
    if fmt == FORMAT_FLOAT32 and len(data) == 12:
        return _VEC32.unpack(data)
    if fmt == FORMAT_FLOAT64 and len(data) == 24:
        return _VEC64.unpack(data)
    return None


# The layout every kinestream-configured MTi streams (counter, time, float32 acc, float32 gyr,
# optionally the status word), decoded with one struct call; anything else takes the general path.
_COMMON = struct.Struct(">3sH3sI3s3f3s3f")
_COMMON_STATUS = struct.Struct(">3sH3sI3s3f3s3f3sI")
_COMMON_IDS = (b"\x10\x20\x02", b"\x10\x60\x04", b"\x40\x20\x0c", b"\x80\x20\x0c")
_STATUS_ID = b"\xe0\x20\x04"


def _unpack_common(payload: bytes) -> tuple | None:
    """(counter, sample_time_fine, acc, gyr, status or None) for the common layout, else None."""
    n = len(payload)
    if n == _COMMON.size:
        v = _COMMON.unpack(payload)
        status = None
    elif n == _COMMON_STATUS.size:
        v = _COMMON_STATUS.unpack(payload)
        if v[12] != _STATUS_ID:
            return None
        status = v[13]
    else:
        return None
    if (v[0], v[2], v[4], v[8]) != _COMMON_IDS:
        return None
    return v[1], v[3], v[5:8], v[9:12], status


def decode_mtdata2(payload: bytes) -> MTData2:
    """Split an MTData2 payload into its fields; never raises (sets ``malformed`` instead)."""
    fast = _unpack_common(payload)
    if fast is not None:
        return MTData2(*fast)
    out = MTData2()
    pos = 0
    n = len(payload)
    while pos < n:
        if n - pos < 3:
            out.malformed = True
            break
        data_id = (payload[pos] << 8) | payload[pos + 1]
        size = payload[pos + 2]
        pos += 3
        if pos + size > n:
            out.malformed = True
            break
        data = payload[pos : pos + size]
        pos += size
        kind = data_id & 0xFFF0
        if kind == DID_PACKET_COUNTER and size == 2:
            out.packet_counter = _U16.unpack(data)[0]
        elif kind == DID_SAMPLE_TIME_FINE and size == 4:
            out.sample_time_fine = _U32.unpack(data)[0]
        elif kind == DID_STATUS_WORD and size == 4:
            out.status = _U32.unpack(data)[0]
        elif kind in (DID_ACCELERATION, DID_RATE_OF_TURN):
            vec = _vector(data_id, data)
            if vec is None:
                out.unknown_ids.append(data_id)
            elif kind == DID_ACCELERATION:
                out.acc_m_s2 = vec
            else:
                out.gyr_rad_s = vec
        elif kind in (DID_PACKET_COUNTER, DID_SAMPLE_TIME_FINE, DID_STATUS_WORD):
            out.malformed = True
        else:
            out.unknown_ids.append(data_id)
    return out


@dataclass
class XbusSampleStats(SampleStats):
    """Counters of one :class:`XbusSampleDecoder` (the framing counters are in the parser)."""

    unknown_data_ids: int = 0  #: MTData2 packets skipped by their size field
    malformed: int = 0  #: MTData2 payloads that were cut or inconsistent
    other_messages: int = 0  #: non-MTData2 messages seen (acks, wake-ups, errors) and skipped
    error_messages: int = 0  #: Error (0x42) messages among them
    wakeups: int = 0  #: WakeUp (0x3E) messages among them: the device restarted


class XbusSampleDecoder:
    """Per-port decoder: Xbus bytes or messages -> :class:`ImuSample` (``t_s`` = NaN).

    Unwraps PacketCounter (u16) and SampleTimeFine (u32, 10 kHz). ``t_device_s`` is the unwrapped
    SampleTimeFine in seconds since this device's first sample; ``seq`` the unwrapped counter. When
    a message lacks SampleTimeFine the counter times the nominal period is used (and vice versa).

    Flags: ``GAP_BEFORE`` when samples were lost, ``DUPLICATE`` for a repeated or stale (older)
    sample, ``SATURATED`` from the StatusWord clip bits, ``INVALID`` when acc/gyr are missing or
    non-finite, ``CLOCK_JUMP`` when the device clock restarted or leapt (counter and time disagree,
    or time ran backwards beyond a stale repeat); then unwrapping restarts and ``t_device_s`` and
    ``seq`` continue monotonically one nominal period after the last sample.

    Args:
        segment: segment name stamped on the samples.
        rate_hz: nominal output rate; used before the period is measured and when a field is missing.
        jump_tolerance_s: a disagreement between the counter step and the time step larger than this
            is a clock jump.
        stale_window: a counter/time step backwards by at most this many samples is a stale repeat
            (DUPLICATE) rather than a clock jump.
    """

    def __init__(
        self,
        segment: str,
        rate_hz: float = 200.0,
        jump_tolerance_s: float = 0.5,
        stale_window: int = 64,
    ) -> None:
        self.segment = segment
        self.parser = XbusParser()
        self.stats = XbusSampleStats()
        self._nominal_ticks = SAMPLE_TIME_FINE_HZ / float(rate_hz)
        self._period_ticks = self._nominal_ticks  # refined from consecutive samples
        self._jump_ticks = jump_tolerance_s * SAMPLE_TIME_FINE_HZ
        self._stale = int(stale_window)
        self._last_counter: int | None = None
        self._last_stf: int | None = None
        self._seq = 0  # unwrapped counter of the last sample
        self._ticks = 0  # unwrapped SampleTimeFine of the last sample, relative to the first
        self.device_id: int | None = None

    @property
    def period_s(self) -> float:
        """Sample period on the device clock, s (measured from consecutive samples once seen)."""
        return self._period_ticks / SAMPLE_TIME_FINE_HZ

    def feed(self, data: bytes) -> list[ImuSample]:
        """Bytes in (any chunking) -> samples out."""
        out = []
        for msg in self.parser.feed(data):
            s = self.decode(msg)
            if s is not None:
                out.append(s)
        return out

    def flush(self) -> list[ImuSample]:
        """End of stream: samples of messages that were held behind an unfinished candidate."""
        return [s for s in map(self.decode, self.parser.flush()) if s is not None]

    def decode(self, msg: XbusMessage) -> ImuSample | None:
        """One message -> a sample (MTData2) or None (other message ids are counted and skipped)."""
        st = self.stats
        if msg.mid != MID_MTDATA2:
            st.other_messages += 1
            if msg.mid == MID_ERROR:
                st.error_messages += 1
                log.warning("%s: device reported error code %s", self.segment,
                            msg.payload[0] if msg.payload else "?")
            elif msg.mid == MID_WAKEUP:
                st.wakeups += 1
                log.warning("%s: device sent WakeUp in the data stream (it restarted)", self.segment)
            elif msg.mid == MID_DEVICE_ID and len(msg.payload) >= 4:
                self.device_id = _U32.unpack_from(msg.payload)[0]
            return None
        fast = _unpack_common(msg.payload)
        if fast is not None:
            counter, stf, a, g, status = fast
        else:
            fields = decode_mtdata2(msg.payload)
            st.unknown_data_ids += len(fields.unknown_ids)
            if fields.malformed:
                st.malformed += 1
            counter, stf = fields.packet_counter, fields.sample_time_fine
            a, g, status = fields.acc_m_s2, fields.gyr_rad_s, fields.status
            if counter is None and stf is None:
                st.malformed += 1
                return None
        # Fast path for the ordinary next sample; everything else goes through _advance.
        lc, lt = self._last_counter, self._last_stf
        if (
            lc is not None and lt is not None and counter is not None and stf is not None
            and counter == (lc + 1) & 0xFFFF
            and abs(((stf - lt) & 0xFFFFFFFF) - self._period_ticks) < 0.25 * self._period_ticks
        ):
            dt = (stf - lt) & 0xFFFFFFFF
            self._period_ticks += 0.05 * (dt - self._period_ticks)
            self._ticks += dt
            self._seq += 1
            self._last_counter, self._last_stf = counter, stf
            flags = 0
        else:
            flags = self._advance(counter, stf)
        if a is None or g is None or not math.isfinite(a[0] + a[1] + a[2] + g[0] + g[1] + g[2]):
            flags |= _INVALID
            st.invalid += 1
        if status is not None and status & STATUS_SATURATION_MASK:
            flags |= _SATURATED
            st.saturated += 1
        st.samples += 1
        return ImuSample(
            self.segment,
            self._ticks / SAMPLE_TIME_FINE_HZ,
            math.nan,
            np.array(a if a is not None else _NAN3),
            np.array(g if g is not None else _NAN3),
            self._seq,
            SampleFlag(flags) if flags else SampleFlag.NONE,
        )

    def _advance(self, counter: int | None, stf: int | None) -> int:
        """Update the unwrapped counter/time from one sample; return the timing flags."""
        st = self.stats
        last_c, last_t = self._last_counter, self._last_stf
        if last_c is None and last_t is None:
            self._last_counter, self._last_stf = counter, stf
            return 0
        nominal = self._period_ticks
        dc = None if counter is None or last_c is None else (counter - last_c) & 0xFFFF
        dt = None if stf is None or last_t is None else (stf - last_t) & 0xFFFFFFFF
        # Backward steps (as signed numbers) within the stale window: a repeated/older message.
        back_c = dc is not None and dc != 0 and dc >= 0x10000 - self._stale
        back_t = dt is not None and dt != 0 and dt >= 0x1_0000_0000 - self._stale * nominal
        if (dc == 0 and dt in (None, 0)) or (dt == 0 and dc is None):
            st.duplicates += 1
            return _DUPLICATE
        if (back_c or dc is None) and (back_t or dt is None) and (back_c or back_t):
            st.duplicates += 1
            return _DUPLICATE
        # Forward step in samples, from the time when available (resolves counter wraps).
        if dt is not None:
            if dt >= 0x8000_0000:
                return self._jump(counter, stf)
            steps = round(dt / nominal)
            if dc is not None:
                # The counter says how many samples; the time must agree within the tolerance.
                k = dc + 0x10000 * round((dt / nominal - dc) / 0x10000)
                if abs(dt - k * nominal) > self._jump_ticks or k <= 0:
                    return self._jump(counter, stf)
                steps = k
            if steps <= 0:
                return self._jump(counter, stf)
            if dc == 1:
                self._period_ticks += 0.05 * (dt - self._period_ticks)
            self._ticks += dt
        else:
            if dc >= 0x8000:
                return self._jump(counter, stf)
            steps = dc
            self._ticks += round(dc * nominal)
        self._seq += steps
        self._last_counter = counter if counter is not None else last_c
        self._last_stf = stf if stf is not None else last_t
        if steps > 1:
            st.counter_gaps += steps - 1
            st.gap_events += 1
            return _GAP
        return 0

    def _jump(self, counter: int | None, stf: int | None) -> int:
        self.stats.clock_jumps += 1
        log.warning("%s: device clock jumped (counter %s, SampleTimeFine %s); restarting unwrap",
                    self.segment, counter, stf)
        self._seq += 1
        self._ticks += round(self._period_ticks)
        self._last_counter, self._last_stf = counter, stf
        return _JUMP

    def counters(self) -> dict[str, int]:
        """Framing and sample counters in one flat dict."""
        p, s = self.parser.stats, self.stats
        return {
            "messages": p.messages,
            "bytes": p.bytes_in,
            "dropped_bytes": p.dropped_bytes,
            "bad_checksums": p.bad_checksums,
            **s.as_dict(),
        }
