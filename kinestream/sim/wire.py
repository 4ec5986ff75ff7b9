"""Simulated samples -> serial byte streams -> host reads, as a recorder would capture them.

Per port the device emits one message per sample (Xbus MTData2, or a khub frame per sensor) about
0.8 ms after sampling; bytes leave at the port's baud rate (10 bits a byte). The host reads each
port every ~8 ms (with jitter), so one read holds several messages and a message can be split
across two reads. ``host_ns`` is the host monotonic clock (own origin, own drift against the
pelvis clock) at the moment of the read.

Faults (:class:`FaultSpec`) are applied on the way: garbage bursts between messages, random bit
flips, whole reads lost, and one port that goes silent for a while. Every fault that was applied
is listed in the returned :class:`PortStream` so tests know what a decoder should report.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field

import numpy as np

from kinestream.drivers import khub, xbus
from kinestream.errors import KinestreamError

log = logging.getLogger(__name__)

XBUS_BAUD = 921_600
KHUB_BAUD = 3_000_000
EMIT_DELAY_S = 0.8e-3  #: sample instant -> first byte on the wire
READ_PERIOD_S = 8e-3  #: host read cadence per port
READ_JITTER_S = 1.5e-3  #: extra random delay of each read


class FaultSpecError(KinestreamError):
    """A ``--faults`` option could not be parsed (names the bad item and the accepted ones)."""


@dataclass(frozen=True)
class FaultSpec:
    """Wire faults to inject (all zero = a clean capture).

    Attributes:
        garbage_per_s: garbage bursts (1-64 random bytes, between messages) per second per port.
        bitflip_per_byte: probability that a byte gets one bit flipped.
        drop_read_prob: probability that a whole host read is lost.
        silent_s: length of one silence of one port (a non-pelvis port for Xbus), s; 0 = none.
    """

    garbage_per_s: float = 0.0
    bitflip_per_byte: float = 0.0
    drop_read_prob: float = 0.0
    silent_s: float = 0.0

    DEFAULTS = {"garbage": 0.5, "bitflips": 2e-5, "drops": 2e-3, "silence": 3.0}
    FIELDS = {"garbage": "garbage_per_s", "bitflips": "bitflip_per_byte", "drops": "drop_read_prob",
              "silence": "silent_s"}

    @property
    def any(self) -> bool:
        return any(v > 0 for v in asdict(self).values())

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def parse(cls, text: str | None) -> FaultSpec:
        """``"all"``, ``"none"`` or a comma list of ``garbage``, ``bitflips``, ``drops``, ``silence``,
        each optionally ``=VALUE`` (garbage: bursts/s, bitflips: per byte, drops: per read,
        silence: seconds), e.g. ``"garbage=2,silence=5"``."""
        if text is None or text.strip().lower() in ("", "none"):
            return cls()
        values: dict[str, float] = {}
        for item in text.split(","):
            item = item.strip().lower()
            if not item:
                continue
            name, _, value = item.partition("=")
            if name == "all" and not value:
                values.update({cls.FIELDS[k]: v for k, v in cls.DEFAULTS.items()})
                continue
            if name not in cls.FIELDS:
                raise FaultSpecError(
                    f"--faults: unknown fault {name!r}; use all, none or a comma list of "
                    f"{', '.join(cls.FIELDS)} (each optionally =VALUE)"
                )
            try:
                v = float(value) if value else cls.DEFAULTS[name]
            except ValueError:
                raise FaultSpecError(f"--faults: {item!r}: the value after '=' must be a number") from None
            if not v >= 0.0 or (name in ("bitflips", "drops") and v > 0.5):
                raise FaultSpecError(f"--faults: {item!r}: value out of range (>= 0; bitflips/drops <= 0.5)")
            values[cls.FIELDS[name]] = v
        return cls(**values)


@dataclass
class PortStream:
    """The reads of one port plus what was done to them.

    Attributes:
        index: port index in the capture manifest.
        host_ns: (R,) int64 host clock of each read, ns.
        chunks: the R byte strings read.
        messages: number of sample messages encoded.
        faults: applied faults: ``garbage_bursts``, ``garbage_bytes``, ``bitflips``,
            ``dropped_reads``, ``dropped_bytes``, ``silent`` ([start_s, end_s] on the pelvis clock).
    """

    index: int
    host_ns: np.ndarray
    chunks: list[bytes]
    messages: int
    faults: dict = field(default_factory=dict)


@dataclass(frozen=True)
class HostClock:
    """Host monotonic clock: ``host_ns = origin_ns + t (1 + drift_ppm 1e-6) 1e9``, t on the pelvis clock."""

    origin_ns: int
    drift_ppm: float

    def ns(self, t_s: np.ndarray) -> np.ndarray:
        scaled = np.asarray(t_s) * (1.0 + self.drift_ppm * 1e-6) * 1e9
        return self.origin_ns + np.round(scaled).astype(np.int64)


def xbus_messages(seq: np.ndarray, stf: np.ndarray, acc: np.ndarray, gyr: np.ndarray, clip: np.ndarray,
                  float64: bool = False) -> list[bytes]:
    """One MTData2 message per sample (PacketCounter, SampleTimeFine, acc, gyr, StatusWord)."""
    status = 0x1 | (clip.astype(np.int64) << 8)  # SelfTestOk + ClipAccX..ClipGyrZ (bits 8-13)
    enc = xbus.encode_mtdata2
    return [enc(int(c), int(t), a, g, int(s), float64)
            for c, t, a, g, s in zip(seq, stf, acc.tolist(), gyr.tolist(), status, strict=True)]


def khub_frames(sensor: np.ndarray, seq: np.ndarray, hub_us: np.ndarray, acc: np.ndarray, gyr: np.ndarray,
                clip: np.ndarray) -> list[bytes]:
    """One khub frame per sample (flags bit 0 = any axis saturated)."""
    enc = khub.encode_frame
    return [enc(int(i), int(q), int(h), a, g, int(c != 0))
            for i, q, h, a, g, c in zip(sensor, seq, hub_us, acc.tolist(), gyr.tolist(), clip, strict=True)]


def _arrival(emit_s: np.ndarray, lengths: np.ndarray, byte_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Start time of each message on a serial line (messages queue behind each other) and the
    cumulative byte count before each message."""
    before = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    s = np.maximum.accumulate(emit_s - before * byte_s)
    return s + before * byte_s, before


def serialise(
    index: int, messages: list[bytes], emit_s: np.ndarray, baud: int, host: HostClock,
    rng: np.random.Generator, faults: FaultSpec, t_end_s: float, silent: tuple[float, float] | None = None,
) -> PortStream:
    """Turn one port's messages (emitted at ``emit_s``, pelvis clock) into host reads."""
    applied = {"garbage_bursts": 0, "garbage_bytes": 0, "bitflips": 0, "dropped_reads": 0,
               "dropped_bytes": 0, "silent": list(silent) if silent else None}
    n_msg = len(messages)
    msgs, emit = list(messages), np.asarray(emit_s, dtype=float)
    if faults.garbage_per_s > 0 and n_msg > 1:
        span = emit[-1] - emit[0]
        n_bursts = int(rng.poisson(faults.garbage_per_s * span))
        where = np.sort(rng.integers(1, n_msg, n_bursts))
        pieces, t_pieces, last = [], [], 0
        for w in where:
            pieces.extend(msgs[last:w])
            t_pieces.extend(emit[last:w])
            junk = rng.integers(0, 256, int(rng.integers(1, 65)), dtype=np.uint8).tobytes()
            pieces.append(junk)
            t_pieces.append(emit[w - 1] + 0.2 * (emit[w] - emit[w - 1]))
            applied["garbage_bytes"] += len(junk)
            last = w
        pieces.extend(msgs[last:])
        t_pieces.extend(emit[last:])
        msgs, emit = pieces, np.asarray(t_pieces)
        applied["garbage_bursts"] = n_bursts
    lengths = np.array([len(m) for m in msgs], dtype=np.int64)
    stream = bytearray(b"".join(msgs))
    if faults.bitflip_per_byte > 0 and stream:
        n_flip = int(rng.binomial(len(stream), faults.bitflip_per_byte))
        pos = rng.integers(0, len(stream), n_flip)
        bits = rng.integers(0, 8, n_flip)
        for p, b in zip(pos, bits, strict=True):
            stream[p] ^= 1 << int(b)
        applied["bitflips"] = n_flip
    byte_s = 10.0 / baud
    start, before = _arrival(emit, lengths, byte_s)
    total = int(lengths.sum())
    # host reads: every ~8 ms with jitter, from a random phase until everything has arrived
    t_last = max(t_end_s, float(start[-1] + lengths[-1] * byte_s)) + READ_PERIOD_S
    t0 = float(emit[0]) + rng.uniform(0.0, READ_PERIOD_S)
    n_reads = int(np.ceil((t_last - t0) / READ_PERIOD_S)) + 1
    reads = t0 + READ_PERIOD_S * np.arange(n_reads) + rng.uniform(0.0, READ_JITTER_S, n_reads)
    reads = np.maximum.accumulate(reads)
    # bytes available at each read time
    k = np.searchsorted(start, reads, side="right") - 1
    valid = k >= 0
    avail = np.zeros(n_reads, dtype=np.int64)
    kk = k[valid]
    done = np.clip(np.floor((reads[valid] - start[kk]) / byte_s).astype(np.int64), 0, lengths[kk])
    avail[valid] = before[kk] + done
    avail = np.maximum.accumulate(np.minimum(avail, total))
    avail[-1] = total
    cuts = np.concatenate([[0], avail])
    keep = np.nonzero(np.diff(cuts) > 0)[0]
    drop = np.zeros(len(keep), dtype=bool)
    if faults.drop_read_prob > 0:
        drop |= rng.uniform(size=len(keep)) < faults.drop_read_prob
    if silent is not None:
        drop |= (reads[keep] >= silent[0]) & (reads[keep] < silent[1])
    host_ns = host.ns(reads[keep])
    chunks = []
    kept_ns = []
    for j, r in enumerate(keep):
        piece = bytes(stream[cuts[r]:cuts[r + 1]])
        if drop[j]:
            applied["dropped_reads"] += 1
            applied["dropped_bytes"] += len(piece)
            continue
        chunks.append(piece)
        kept_ns.append(host_ns[j])
    return PortStream(index, np.asarray(kept_ns, dtype=np.int64), chunks, n_msg, applied)


__all__ = ["FaultSpec", "FaultSpecError", "HostClock", "KHUB_BAUD", "PortStream", "XBUS_BAUD", "khub_frames",
           "serialise", "xbus_messages"]
