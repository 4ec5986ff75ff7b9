"""``python -m kinestream.bench drivers``: parse throughput and CPU cost of the wire drivers.

For Xbus (7 ports) and khub (1 port) it reports samples/s, MB/s and CPU µs per sample for
(a) decoding alone and (b) the whole capture source (decode + time alignment + merge), then the
share of one core needed for 7 × 200 Hz live (goal < 2 %). Uses the shared reference recordings
when ``../shared`` is present, otherwise synthesised byte streams. Prints a table; asserts nothing.

Options: ``--seconds S`` (data per protocol, default 30), ``--repeat N`` (best of N runs, default 3),
``--synthetic`` (ignore ../shared).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from kinestream.bench import SHARED_DIR
from kinestream.capture import CaptureReader, CaptureRecord, CaptureWriter
from kinestream.conventions import SEGMENTS
from kinestream.drivers.khub import KhubParser, encode_frame
from kinestream.drivers.xbus import XbusSampleDecoder, encode_mtdata2
from kinestream.sources import CaptureSource

SHARED = SHARED_DIR / "recordings"
LIVE_RATE = 7 * 200.0  # samples/s of a live seven-IMU box


def synth_records(protocol: str, seconds: float, rate_hz: float = 200.0, read_s: float = 0.008,
                  seed: int = 0) -> tuple[list[dict], list[CaptureRecord]]:
    """Manifest ports and capture records of a synthetic 7-IMU stream (Xbus: 7 ports, khub: 1 port).

    Devices get ±30 ppm clock drift and random SampleTimeFine origins (Xbus); the host reads every
    ``read_s`` seconds, so messages are split across records as on a real link.
    """
    rng = np.random.default_rng(seed)
    n = int(seconds * rate_hz)
    if protocol == "xbus":
        ports = [{"index": i, "segment": s, "protocol": "xbus", "baud": 921600}
                 for i, s in enumerate(SEGMENTS)]
        streams = []
        for i in range(len(SEGMENTS)):
            drift = rng.uniform(-30e-6, 30e-6)
            t = rng.uniform(0, 0.1) + np.arange(n) / rate_hz / (1 + drift)
            stf0 = int(rng.integers(0, 2**32))
            msgs = [encode_mtdata2(k, stf0 + 50 * k, rng.normal(0, 3, 3), rng.normal(0, 1, 3), status=0)
                    for k in range(n)]
            streams.append((i, t, msgs))
    elif protocol == "khub":
        ports = [{"index": 0, "protocol": "khub", "baud": 921600,
                  "sensors": {str(i): s for i, s in enumerate(SEGMENTS)}}]
        t = np.repeat(np.arange(n) / rate_hz, len(SEGMENTS))
        msgs = [encode_frame(j % 7, j // 7, 1_000_000 + 5000 * (j // 7), rng.normal(0, 3, 3),
                             rng.normal(0, 1, 3)) for j in range(n * len(SEGMENTS))]
        streams = [(0, t, msgs)]
    else:
        raise ValueError(f"unknown protocol {protocol!r}")
    records = []
    for port, t, msgs in streams:
        data = b"".join(msgs)
        sizes = np.array([len(m) for m in msgs])
        ends = np.cumsum(sizes)
        byte_s = 10 / 921600
        done = t + sizes * byte_s
        reads = np.arange(read_s, t[-1] + 2 * read_s, read_s) + rng.uniform(0, 0.002)
        pos = 0
        for r in reads:
            # A message is sent from its sample time on, ~11 µs per byte at 921600 baud: whole messages
            # before the read, and the one being transmitted arrives partly.
            k = int(np.searchsorted(done, r))
            upto = ends[k - 1] if k else 0
            if k < len(msgs) and t[k] <= r:
                upto += int((r - t[k]) / byte_s)
            if upto > pos:
                records.append(CaptureRecord(int(r * 1e9), port, data[pos:upto]))
                pos = upto
        if pos < len(data):
            records.append(CaptureRecord(int((reads[-1] + read_s) * 1e9), port, data[pos:]))
    records.sort(key=lambda r: r.host_ns)
    return ports, records


def _decode_only(ports: list[dict], records: list[CaptureRecord]) -> int:
    decoders = {}
    for p in ports:
        if p["protocol"] == "xbus":
            decoders[p["index"]] = XbusSampleDecoder(p["segment"])
        else:
            decoders[p["index"]] = KhubParser({int(k): v for k, v in p["sensors"].items()})
    n = 0
    for rec in records:
        n += len(decoders[rec.port].feed(rec.data))
    return n


def _load(protocol: str, seconds: float, synthetic: bool) -> tuple[str, list[dict], list[CaptureRecord]]:
    name = "s01-treadmill" if protocol == "xbus" else "s02-treadmill"
    path = SHARED / name / "recording.kcap"
    if not synthetic and path.is_file():
        reader = CaptureReader(path)
        first = None
        records = []
        for rec in reader:
            first = rec.host_ns if first is None else first
            if rec.host_ns - first > seconds * 1e9:
                break
            records.append(rec)
        return name, reader.ports, records
    ports, records = synth_records(protocol, seconds)
    return "synthetic", ports, records


def _source_run(ports, records, tmpdir: Path, tag: str) -> tuple[int, float]:
    path = tmpdir / f"{tag}.kcap"
    with CaptureWriter(path, ports) as w:
        for rec in records:
            w.write(rec.host_ns, rec.port, rec.data)
    t0 = time.process_time()
    n = sum(1 for _ in CaptureSource(path))
    return n, time.process_time() - t0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m kinestream.bench drivers",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="seconds of data per protocol")
    ap.add_argument("--repeat", type=int, default=3, help="runs per stage; the fastest is reported")
    ap.add_argument("--synthetic", action="store_true", help="use synthesised bytes even if ../shared exists")
    args = ap.parse_args(argv)
    print(f"{'protocol':8} {'data':14} {'stage':16} {'samples':>8} {'samples/s':>11} {'MB/s':>7} "
          f"{'us/sample':>9} {'core % @7x200Hz':>16}")
    with tempfile.TemporaryDirectory() as tmp:
        for protocol in ("xbus", "khub"):
            name, ports, records = _load(protocol, args.seconds, args.synthetic)
            nbytes = sum(len(r.data) for r in records)
            best = []
            for _ in range(args.repeat):
                t0 = time.process_time()
                n = _decode_only(ports, records)
                best.append(time.process_time() - t0)
            rows = [("decode", n, min(best))]
            runs = [_source_run(ports, records, Path(tmp), f"{protocol}{k}") for k in range(args.repeat)]
            rows.append(("decode+align", runs[0][0], min(r[1] for r in runs)))
            for stage, count, secs in rows:
                per = secs / max(count, 1)
                print(f"{protocol:8} {name:14} {stage:16} {count:8d} {count / secs:11.0f} "
                      f"{nbytes / secs / 1e6:7.2f} {per * 1e6:9.2f} {100 * per * LIVE_RATE:16.2f}")
    print(f"CPU time (process_time), best of {args.repeat}; 'decode+align' includes reading the capture "
          "file and the merge.")
    return 0
