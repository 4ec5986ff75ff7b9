"""Sample sources: one iterator interface for capture files and imported recordings.

A :class:`Source` is an iterator of :class:`~kinestream.records.ImuSample` merged across segments in
output-time order (``t_s``: pelvis clock, s since the first pelvis sample), with ``.segments`` and
``.stats`` (per-segment counters). The pipeline only iterates; it never sees the wire format.

* :func:`open_recording` picks the reader from the path: ``*.kcap`` capture files (Xbus and khub
  ports, decoded and time-aligned online), APDM Opal ``*.h5`` and Xsens MT Manager text exports
  (a ``*.txt`` file or a folder of them).
* :func:`load_recording` is the batch helper: the whole recording as numpy arrays per segment.

Ordering: samples are released through a small reorder buffer (``reorder_s``), so the merged stream is
sorted by ``t_s`` whenever a port's data arrives less than ``reorder_s`` late. Samples buffered by the
time aligner at start-up (about one second, see :mod:`kinestream.drivers.timealign`) come out once
their clock is aligned.
"""

from __future__ import annotations

import heapq
import logging
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinestream.capture import CaptureReader
from kinestream.conventions import SEGMENTS
from kinestream.drivers.khub import KhubParser
from kinestream.drivers.timealign import AlignParams, TimeAligner
from kinestream.drivers.xbus import XbusSampleDecoder
from kinestream.errors import RecordingError
from kinestream.records import ImuSample, SampleFlag

log = logging.getLogger(__name__)


class Source:
    """Iterator of :class:`ImuSample` in (approximately) output-time order, merged across segments.

    Attributes:
        segments: segment names this source delivers.
        path: where the data come from (None for live sources).
    """

    segments: tuple[str, ...] = ()
    path: Path | None = None

    def __iter__(self) -> Iterator[ImuSample]:
        return self

    def __next__(self) -> ImuSample:
        raise StopIteration

    @property
    def stats(self) -> dict[str, dict]:
        """Per-segment counters (samples, dropped bytes, checksum errors, gaps, duplicates, ...)."""
        return {}

    def close(self) -> None:
        """Release files or ports (idempotent)."""

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _rename(segment: str, segment_map: dict[str, str] | None) -> str:
    return segment_map.get(segment, segment) if segment_map else segment


class _Port:
    __slots__ = ("index", "protocol", "decoder", "clock", "segments")

    def __init__(self, index: int, protocol: str, decoder, clock: str, segments: dict[str, int | None]):
        self.index = index
        self.protocol = protocol
        self.decoder = decoder
        self.clock = clock
        self.segments = segments  # segment -> khub sensor index (None for Xbus)


class PortSet:
    """Decoders and time alignment for a set of serial ports described by manifest port entries.

    The same code serves capture files and live ports: feed each chunk read from a port with its host
    monotonic arrival time and get the samples whose output time (pelvis clock) is known.

    Args:
        ports: manifest entries (protocols.md §3): ``{"index", "protocol": "xbus", "segment"}`` or
            ``{"index", "protocol": "khub", "sensors": {"0": "pelvis", ...}}``.
        segment_map: optional renaming of the entries' segment names.
        reference: segment whose clock is the output time base.
        align: time-alignment tuning.
        rate_hz: nominal Xbus rate (used only before the device period is measured).
        where: names the origin in error messages (a file path, "config").
    """

    def __init__(
        self,
        ports: list[dict],
        segment_map: dict[str, str] | None = None,
        reference: str = "pelvis",
        align: AlignParams | None = None,
        rate_hz: float = 200.0,
        where: str = "ports",
    ) -> None:
        self._ports: dict[int, _Port] = {}
        seen: dict[str, str] = {}
        for entry in ports:
            index = int(entry["index"])
            if entry["protocol"] == "xbus":
                seg = _rename(entry["segment"], segment_map)
                port = _Port(index, "xbus", XbusSampleDecoder(seg, rate_hz=rate_hz), f"xbus{index}",
                             {seg: None})
            elif entry["protocol"] == "khub":
                try:
                    sensors = {int(k): _rename(str(v), segment_map) for k, v in entry["sensors"].items()}
                except (TypeError, ValueError, AttributeError):
                    raise RecordingError(
                        f"{where}: khub port {index} 'sensors' must map sensor indices to segments"
                    ) from None
                port = _Port(index, "khub", KhubParser(sensors), f"khub{index}",
                             {seg: i for i, seg in sensors.items()})
            else:
                raise RecordingError(f"{where}: port {index} has unknown protocol {entry['protocol']!r}")
            for seg in port.segments:
                if seg in seen:
                    raise RecordingError(
                        f"{where}: segment {seg!r} is on both {seen[seg]} and port {index}; "
                        "fix the port list or pass a segment_map"
                    )
                seen[seg] = f"port {index}"
                if seg not in SEGMENTS:
                    log.warning("%s: port %d carries segment %r, which is not one of %s",
                                where, index, seg, ", ".join(SEGMENTS))
            self._ports[index] = port
        self.segments: tuple[str, ...] = tuple(seen)
        self.aligner = TimeAligner(reference=reference, params=align)
        self.unknown_port_records = 0
        self._last_host: dict[int, int] = {}

    @property
    def pending(self) -> int:
        """Samples held by the aligner because their clock is not aligned yet."""
        return self.aligner.pending

    def feed(self, host_ns: int, port: int, data: bytes) -> list[ImuSample]:
        """One chunk read from ``port`` at host monotonic time ``host_ns`` -> aligned samples."""
        p = self._ports.get(port)
        if p is None:
            self.unknown_port_records += 1
            return []
        self._last_host[port] = host_ns
        samples = p.decoder.feed(data)
        if not samples:
            return samples
        return self.aligner.push_many(samples, host_ns, p.clock)

    def flush(self) -> list[ImuSample]:
        """End of stream: what the decoders and the aligner still hold."""
        out: list[ImuSample] = []
        for index, p in self._ports.items():
            for s in p.decoder.flush():
                out += self.aligner.push(s, self._last_host.get(index, 0), p.clock)
        return out + self.aligner.flush()

    @property
    def stats(self) -> dict[str, dict]:
        """Per segment: decoder counters, port, protocol, clock and the clock estimate vs the pelvis."""
        clocks = self.aligner.clock_info()
        out: dict[str, dict] = {}
        for port in self._ports.values():
            ck = clocks.get(port.clock, {})
            for seg, sensor in port.segments.items():
                if port.protocol == "xbus":
                    d = dict(port.decoder.counters())
                else:
                    d = dict(port.decoder.counters(sensor))
                    d["sensor"] = sensor
                d["port"] = port.index
                d["protocol"] = port.protocol
                d["clock"] = port.clock
                d["drift_ppm"] = ck.get("drift_ppm", math.nan)
                d["offset_s"] = ck.get("offset_s", math.nan)
                d["clock_reference"] = ck.get("reference", False)
                out[seg] = d
        return out


class TimeMerger:
    """Reorder buffer: merges aligned samples of several clocks into ``t_s`` order.

    A sample is released once the newest time seen is ``reorder_s`` past it. While a clock is still
    warming up (``pending`` > 0 in :meth:`push`: start-up, a port that starts late, a clock jump) all
    output is held, for at most ``max_hold_s``, so that clock's samples can be slotted in order.
    """

    def __init__(self, reorder_s: float = 0.05, max_hold_s: float = 3.0) -> None:
        self.reorder_s = float(reorder_s)
        self.max_hold_s = float(max_hold_s)
        self._heap: list[tuple[float, int, ImuSample]] = []
        self._tie = 0
        self._t_max = -math.inf
        self._hold_from: float | None = None

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, samples: list[ImuSample], pending: int = 0) -> list[ImuSample]:
        """Add aligned samples; return those now ready, in ``t_s`` order."""
        heap = self._heap
        for a in samples:
            self._tie += 1
            heapq.heappush(heap, (a.t_s, self._tie, a))
            if a.t_s > self._t_max:
                self._t_max = a.t_s
        limit = self._t_max - self.reorder_s
        if pending:
            if self._hold_from is None or not math.isfinite(self._hold_from):
                self._hold_from = self._t_max
            if not math.isfinite(self._t_max) or self._t_max - self._hold_from < self.max_hold_s:
                return []
        else:
            self._hold_from = None
        out = []
        while heap and heap[0][0] < limit:
            out.append(heapq.heappop(heap)[2])
        return out

    def drain(self) -> list[ImuSample]:
        """Everything still buffered, in ``t_s`` order."""
        out = [heapq.heappop(self._heap)[2] for _ in range(len(self._heap))]
        self._hold_from = None
        return out


class CaptureSource(Source):
    """Samples of a ``.kcap`` capture: every port decoded, every clock aligned to the pelvis clock.

    Args:
        path: the capture file.
        segment_map: optional renaming of the manifest's segment names (e.g. to fix swapped sensors).
        reference: segment whose clock is the output time base.
        reorder_s: reorder buffer depth in output time, s.
        align: time-alignment tuning.
        rate_hz: nominal Xbus rate (used only before the device period is measured).
        max_hold_s: while a clock is still being aligned (start-up, a port that starts late, a clock
            jump) the merge holds output so those samples come out in order, for at most this long.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        segment_map: dict[str, str] | None = None,
        reference: str = "pelvis",
        reorder_s: float = 0.05,
        align: AlignParams | None = None,
        rate_hz: float = 200.0,
        max_hold_s: float = 3.0,
    ) -> None:
        self.path = Path(path)
        self.reader = CaptureReader(self.path)
        self.manifest = self.reader.manifest
        self.portset = PortSet(self.reader.ports, segment_map=segment_map, reference=reference, align=align,
                             rate_hz=rate_hz, where=str(self.path))
        self.segments = self.portset.segments
        self.aligner = self.portset.aligner
        self._merger = TimeMerger(reorder_s, max_hold_s)
        self._records = iter(self.reader)
        self._ready: list[ImuSample] = []
        self._ready_pos = 0
        self._done = False

    @property
    def unknown_port_records(self) -> int:
        return self.portset.unknown_port_records

    def __next__(self) -> ImuSample:
        while self._ready_pos >= len(self._ready):
            if self._done:
                raise StopIteration
            self._ready = []
            self._ready_pos = 0
            self._pump()
        s = self._ready[self._ready_pos]
        self._ready_pos += 1
        return s

    def _pump(self) -> None:
        """Read records until some samples are ready (or the file ends)."""
        feed, merge = self.portset.feed, self._merger.push
        for rec in self._records:
            aligned = feed(rec.host_ns, rec.port, rec.data)
            ready = merge(aligned, self.portset.pending)
            if ready:
                self._ready = ready
                return
        self._ready = merge(self.portset.flush()) + self._merger.drain()
        self._done = True

    @property
    def truncated_bytes(self) -> int:
        return self.reader.truncated_bytes

    @property
    def stats(self) -> dict[str, dict]:
        return self.portset.stats

    def close(self) -> None:
        self._done = True
        self._ready = []
        self._ready_pos = 0


@dataclass
class SegmentData:
    """All samples of one segment on the output time base.

    Attributes:
        t_s: (N,) output time, s (pelvis clock since the first pelvis sample), non-decreasing.
        acc_m_s2: (N, 3) specific force, sensor frame, m/s².
        gyr_rad_s: (N, 3) angular rate, sensor frame, rad/s.
        flags: (N,) :class:`SampleFlag` bits (int).
        seq: (N,) unwrapped device sample counter.
        t_device_s: (N,) the device's own clock, s since its first sample.
    """

    t_s: np.ndarray
    acc_m_s2: np.ndarray
    gyr_rad_s: np.ndarray
    flags: np.ndarray
    seq: np.ndarray
    t_device_s: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def rate_hz(self) -> float:
        """Mean sample rate on the output time base, Hz (NaN with fewer than two samples)."""
        if len(self.t_s) < 2:
            return math.nan
        return (len(self.t_s) - 1) / float(self.t_s[-1] - self.t_s[0])


@dataclass
class Recording:
    """A whole recording in memory: per-segment arrays plus the source's counters.

    Attributes:
        segments: segment name -> :class:`SegmentData`.
        stats: segment name -> counters (see :attr:`Source.stats`).
        path: the file it came from.
        meta: format-specific facts (capture manifest, importer header ...).
    """

    segments: dict[str, SegmentData]
    stats: dict[str, dict]
    path: Path | None = None
    meta: dict = field(default_factory=dict)


def open_recording(path: str | os.PathLike, segment_map: dict[str, str] | None = None, **kwargs) -> Source:
    """Open a recording as a :class:`Source`, choosing the reader from the path.

    Args:
        path: ``*.kcap`` capture, APDM ``*.h5`` file, or an Xsens MT Manager ``*.txt`` export (or a
            folder of them).
        segment_map: for captures, a renaming of manifest segment names; for imports, device id or
            sensor label -> segment (added to the importer's defaults).
        kwargs: passed to the reader (e.g. ``reference``, ``reorder_s`` for captures; ``rate_hz`` for
            MT Manager text files).
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".kcap":
        return CaptureSource(p, segment_map=segment_map, **kwargs)
    if suffix in (".h5", ".hdf5"):
        from kinestream.drivers.importers import read_apdm_h5

        return ArraySource(read_apdm_h5(p, segment_map=segment_map, **kwargs))
    if suffix == ".txt" or p.is_dir():
        from kinestream.drivers.importers import read_mtmanager

        return ArraySource(read_mtmanager(p, segment_map=segment_map, **kwargs))
    if not p.exists():
        raise RecordingError(f"{p}: no such file or folder")
    raise RecordingError(
        f"{p}: unknown recording type {suffix or '(no suffix)'!r}; expected .kcap, .h5 or an MT Manager "
        ".txt export (or a folder of them)"
    )


class ArraySource(Source):
    """A :class:`Source` over an in-memory :class:`Recording` (imported files), merged by ``t_s``."""

    def __init__(self, recording: Recording) -> None:
        self.recording = recording
        self.path = recording.path
        self.segments = tuple(recording.segments)
        self._it = self._generate()

    def _generate(self) -> Iterator[ImuSample]:
        segs = [(name, d) for name, d in self.recording.segments.items() if len(d)]
        if not segs:
            return
        t = np.concatenate([d.t_s for _, d in segs])
        which = np.concatenate([np.full(len(d), k) for k, (_, d) in enumerate(segs)])
        idx = np.concatenate([np.arange(len(d)) for _, d in segs])
        order = np.argsort(t, kind="stable")
        for j in order:
            name, d = segs[which[j]]
            i = idx[j]
            yield ImuSample(
                segment=name,
                t_device_s=float(d.t_device_s[i]) if d.t_device_s is not None else float(d.t_s[i]),
                t_s=float(d.t_s[i]),
                acc_m_s2=d.acc_m_s2[i].copy(),
                gyr_rad_s=d.gyr_rad_s[i].copy(),
                seq=int(d.seq[i]),
                flags=SampleFlag(int(d.flags[i])),
            )

    def __next__(self) -> ImuSample:
        return next(self._it)

    @property
    def stats(self) -> dict[str, dict]:
        return self.recording.stats


def load_recording(path: str | os.PathLike, segment_map: dict[str, str] | None = None, **kwargs) -> Recording:
    """Read a whole recording into per-segment numpy arrays on the output time base.

    Samples flagged DUPLICATE (a repeated message) are left out, so every ``t_s`` array is
    non-decreasing; they stay counted in ``stats``. Other flags (gaps, saturation, invalid) are kept
    in ``flags``. Arguments as :func:`open_recording`.
    """
    src = open_recording(path, segment_map=segment_map, **kwargs)
    if isinstance(src, ArraySource):
        return src.recording
    cols: dict[str, tuple[list, ...]] = {seg: ([], [], [], [], [], []) for seg in src.segments}
    with src:
        dup = int(SampleFlag.DUPLICATE)
        for s in src:
            if s.flags and s.flags & dup:
                continue
            c = cols[s.segment]
            c[0].append(s.t_s)
            c[1].append(s.acc_m_s2)
            c[2].append(s.gyr_rad_s)
            c[3].append(int(s.flags))
            c[4].append(s.seq)
            c[5].append(s.t_device_s)
    segments = {}
    for seg, (t, acc, gyr, flags, seq, td) in cols.items():
        segments[seg] = SegmentData(
            t_s=np.asarray(t, dtype=float),
            acc_m_s2=np.asarray(acc, dtype=float).reshape(-1, 3),
            gyr_rad_s=np.asarray(gyr, dtype=float).reshape(-1, 3),
            flags=np.asarray(flags, dtype=np.int64),
            seq=np.asarray(seq, dtype=np.int64),
            t_device_s=np.asarray(td, dtype=float),
        )
    meta = {"manifest": src.manifest, "truncated_bytes": src.truncated_bytes} if isinstance(
        src, CaptureSource) else {}
    return Recording(segments=segments, stats=src.stats, path=Path(path), meta=meta)


def _rate(n: int, t0: float | None, t1: float | None) -> float:
    if n < 2 or t0 is None or t1 is None or not t1 > t0:
        return math.nan
    return (n - 1) / (t1 - t0)


def inspect_recording(path: str | os.PathLike, segment_map: dict[str, str] | None = None) -> dict:
    """Read a recording once and summarise it per segment (JSON-serialisable dict).

    Per segment: ``samples``, ``rate_hz`` (on the output time base), ``device_rate_hz`` (samples per
    second of the device's own clock), ``duration_s``, ``first_s`` /
    ``last_s`` (output time, s), the source counters (``dropped_bytes``, ``bad_checksums``,
    ``counter_gaps``, ``duplicates`` ...) and, for captures, the clock estimate against the pelvis clock
    (``drift_ppm``, ``offset_s`` = output time of the device's first sample).
    """
    src = open_recording(path, segment_map=segment_map)
    first: dict[str, float] = {}
    last: dict[str, float] = {}
    first_dev: dict[str, float] = {}
    last_dev: dict[str, float] = {}
    count: dict[str, int] = dict.fromkeys(src.segments, 0)
    dup = int(SampleFlag.DUPLICATE)
    with src:
        for s in src:
            if s.flags and s.flags & dup:
                continue
            seg = s.segment
            if seg not in first:
                first[seg] = s.t_s
                first_dev[seg] = s.t_device_s
            last[seg] = s.t_s
            last_dev[seg] = s.t_device_s
            count[seg] += 1
    stats = src.stats
    segments = {}
    for seg in src.segments:
        n = count[seg]
        t0, t1 = first.get(seg, math.nan), last.get(seg, math.nan)
        dur = t1 - t0 if n else math.nan
        d = {
            "samples": n,
            "rate_hz": (n - 1) / dur if n > 1 and dur > 0 else math.nan,
            "device_rate_hz": _rate(n, first_dev.get(seg), last_dev.get(seg)),
            "duration_s": dur,
            "first_s": t0,
            "last_s": t1,
        }
        for key, value in stats.get(seg, {}).items():
            if key != "samples":
                d[key] = value
        segments[seg] = d
    out = {"path": str(path), "type": type(src).__name__, "segments": segments}
    if isinstance(src, CaptureSource):
        out["format"] = src.manifest.get("format")
        out["ports"] = src.reader.ports
        out["truncated_bytes"] = src.truncated_bytes
        out["unknown_port_records"] = src.unknown_port_records
    elif isinstance(src, ArraySource):
        out["format"] = src.recording.meta.get("format")
    return out
