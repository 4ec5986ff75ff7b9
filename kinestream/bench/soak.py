"""``python -m kinestream.bench soak --hours H``: hours of data through the whole pipeline, at max speed.

The reference recordings (default: ``s01-home`` and ``s01-treadmill`` from ``../shared``, one
subject, so one calibration stays valid) are played one after the other, over and over, as one
continuous sample stream: each lap's output times continue one sample period after the previous
lap's last sample. The stream runs through the real :class:`~kinestream.pipeline.Pipeline`
(capture decoding + time alignment, grid, orientation filters, fixed-lag smoother, listeners) in
this process, as fast as the machine allows, until ``H`` hours of data (output time) have passed.

Every ``--every`` minutes of data it prints one row: data time (h), wall time (min), resident memory
(MB), mean processing time per grid update over the row (ms, all stages; smoother alone), the live
latency p95 (ms), output angle records, the share of NaN angles, and the error counters (source:
dropped bytes + bad checksums + counter gaps + clock jumps; grid: samples skipped and stale steps;
smoother: failures and restarts). At the end a summary compares the first and the last quarter of
the rows (memory slope in MB per hour of data, update time ratio) and says whether each is flat.
Restarts and skipped grid steps are also given against the number of lap boundaries (where the
recording starts again at another pose and the time fit restarts). Prints tables; asserts nothing.

``--hours 24`` is the 24-hour soak; ``--json FILE`` writes the rows; ``--csv FILE`` also sends the
refined angles through the CSV writer (grows by ~150 MB per hour of data).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from kinestream.bench import SHARED_DIR
from kinestream.listeners import Listener
from kinestream.records import ImuSample, JointAngles
from kinestream.sources import open_recording

log = logging.getLogger(__name__)

SHARED = SHARED_DIR / "recordings"
DEFAULT_RECORDINGS = ("s01-home", "s01-treadmill")
_ERROR_KEYS = ("dropped_bytes", "bad_checksums", "counter_gaps", "clock_jumps")


def _rss_mb() -> float:
    """Resident memory of this process, MB (from /proc; NaN where unavailable)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        return math.nan


class LoopedRecordings:
    """The recordings played in turn, again and again, as one stream with continuous output time.

    Args:
        paths: capture files (or anything :func:`~kinestream.sources.open_recording` reads).
        hours: stop after this much output time, h.

    Attributes:
        laps: recordings started so far. stats: per segment, the source counters summed over laps.
    """

    def __init__(self, paths: list[Path], hours: float) -> None:
        self.paths = list(paths)
        self.limit_s = hours * 3600.0
        self.laps = 0
        self._done: dict[str, dict[str, int]] = {}
        self._current = None
        self.t_s = 0.0

    def __iter__(self) -> Iterator[ImuSample]:
        offset = 0.0
        replace = dataclasses.replace
        while True:
            for path in self.paths:
                src = open_recording(path)
                self._current = src
                self.laps += 1
                last, newest, step = 0.0, 0.0, 0.005
                for s in src:
                    t = s.t_s + offset
                    if t > self.limit_s:
                        self._finish(src)
                        return
                    newest = max(newest, s.t_s)
                    if s.segment == "pelvis":
                        if 0.0 < s.t_s - last < 0.05:
                            step = s.t_s - last
                        last = s.t_s
                        self.t_s = t
                    yield replace(s, t_s=t)
                self._finish(src)
                # The next lap starts one sample period after the newest sample of any segment.
                offset += newest + step

    def _finish(self, src) -> None:
        for seg, d in src.stats.items():
            acc = self._done.setdefault(seg, dict.fromkeys(_ERROR_KEYS, 0))
            for k in _ERROR_KEYS:
                acc[k] += int(d.get(k, 0) or 0)
        src.close()
        self._current = None

    @property
    def stats(self) -> dict[str, dict]:
        out = {seg: dict(d) for seg, d in self._done.items()}
        if self._current is not None:
            for seg, d in self._current.stats.items():
                acc = out.setdefault(seg, dict.fromkeys(_ERROR_KEYS, 0))
                for k in _ERROR_KEYS:
                    acc[k] += int(d.get(k, 0) or 0)
        return out

    def errors(self) -> int:
        return sum(d[k] for d in self.stats.values() for k in _ERROR_KEYS)


class SoakMonitor(Listener):
    """Counts the angle records and prints one row every ``every_s`` of data time."""

    def __init__(self, source: LoopedRecordings, every_s: float, out=sys.stdout) -> None:
        self.source = source
        self.every_s = every_s
        self.out = out
        self.pipeline = None
        self.rows: list[dict] = []
        self.records = 0
        self._nan = 0
        self._values = 0
        self._next = every_s
        self._wall0 = time.monotonic()
        self._prev = {"steps": 0, "stage_s": 0.0, "smoother_s": 0.0, "records": 0}

    def on_angles(self, a: JointAngles) -> None:
        self.records += 1
        if a.stage == "refined":
            self._nan += int(np.count_nonzero(np.isnan(a.angles_deg)))
            self._values += a.angles_deg.size
        if a.t_s >= self._next:
            self._next += self.every_s
            self.row(a.t_s)

    def row(self, t_s: float) -> dict:
        st = self.pipeline.stats
        prev = self._prev
        steps = st.steps - prev["steps"]
        total = sum(st.stage_s.values())
        smoother = st.stage_s["smoother"]
        grid = self.pipeline.grid
        est = self.pipeline.estimator
        p95 = self.pipeline.live_latency.percentiles_ms("").get("p95")
        row = {
            "data_h": round(t_s / 3600.0, 4),
            "wall_min": round((time.monotonic() - self._wall0) / 60.0, 2),
            "rss_mb": round(_rss_mb(), 1),
            "update_ms": round(1e3 * (total - prev["stage_s"]) / steps, 4) if steps else None,
            "smoother_ms": round(1e3 * (smoother - prev["smoother_s"]) / steps, 4) if steps else None,
            "live_p95_ms": None if p95 is None else round(p95, 2),
            "records": self.records - prev["records"],
            "nan_pct": round(100.0 * self._nan / self._values, 2) if self._values else None,
            "source_errors": self.source.errors(),
            "grid_skipped": int(grid.skipped),
            "grid_stale": int(grid.stale_steps),
            "smoother_failures": int(est.failures),
            "smoother_restarts": int(est.restarts),
            "laps": self.source.laps,
        }
        self._prev = {"steps": st.steps, "stage_s": total, "smoother_s": smoother, "records": self.records}
        self._nan = self._values = 0
        if not self.rows:
            print(_header(), file=self.out)
        self.rows.append(row)
        print(_format(row), file=self.out, flush=True)
        return row


_COLUMNS = (("data_h", "{:.2f}", 7), ("wall_min", "{:.1f}", 8), ("rss_mb", "{:.1f}", 7),
            ("update_ms", "{:.3f}", 9), ("smoother_ms", "{:.3f}", 11), ("live_p95_ms", "{:.1f}", 11),
            ("records", "{:d}", 8), ("nan_pct", "{:.1f}", 7), ("source_errors", "{:d}", 13),
            ("grid_skipped", "{:d}", 12), ("grid_stale", "{:d}", 10), ("smoother_failures", "{:d}", 17),
            ("smoother_restarts", "{:d}", 17), ("laps", "{:d}", 5))


def _header() -> str:
    return " ".join(name.rjust(w) for name, _, w in _COLUMNS)


def _format(row: dict) -> str:
    return " ".join(("-" if row[k] is None else fmt.format(row[k])).rjust(w) for k, fmt, w in _COLUMNS)


def summarise(rows: list[dict]) -> list[str]:
    """Flatness verdicts: memory slope (MB/h of data), update time and error growth, first vs last
    quarter of the rows (the first row, start-up and self-calibration, is left out)."""
    rows = rows[1:] if len(rows) > 4 else rows
    if len(rows) < 2:
        return ["too few rows for a trend (run longer or use a smaller --every)"]
    q = max(1, len(rows) // 4)
    first, last = rows[:q], rows[-q:]
    h = np.array([r["data_h"] for r in rows])
    rss = np.array([r["rss_mb"] for r in rows])
    slope = float(np.polyfit(h, rss, 1)[0]) if np.ptp(h) > 0 else math.nan

    def mean(rs, key):
        v = [r[key] for r in rs if r[key] is not None]
        return float(np.mean(v)) if v else math.nan

    up_first, up_last = mean(first, "update_ms"), mean(last, "update_ms")
    ratio = up_last / up_first if up_first > 0 else math.nan
    span_h = rows[-1]["data_h"] - rows[0]["data_h"]
    growth = {k: rows[-1][k] - rows[0][k] for k in ("source_errors", "smoother_failures")}
    laps = rows[-1]["laps"] - rows[0]["laps"]
    restarts = rows[-1]["smoother_restarts"] - rows[0]["smoother_restarts"]
    skipped = rows[-1]["grid_skipped"] - rows[0]["grid_skipped"]
    lines = [
        f"memory: {rows[0]['rss_mb']:.1f} -> {rows[-1]['rss_mb']:.1f} MB, slope {slope:+.2f} MB per hour "
        f"of data ({'flat' if slope * 24 < 50 else 'GROWING'}: < 50 MB growth per 24 h)",
        f"update time: first quarter {up_first:.3f} ms, last quarter {up_last:.3f} ms, ratio {ratio:.2f} "
        f"({'flat' if ratio < 1.25 else 'GROWING'}: < 1.25)",
        f"errors over {span_h:.2f} h of data: "
        + ", ".join(f"{k} +{v}" for k, v in growth.items())
        + f" ({'flat' if not any(growth.values()) else 'GROWING'})",
        f"grid steps skipped: +{skipped} over {laps} lap boundaries (each seam of the looped replay skips a "
        f"few while its time fit starts)",
        f"smoother restarts: {restarts} over {laps} lap boundaries",
    ]
    return lines


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m kinestream.bench soak", description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0, help="hours of data (output time); 24 for the soak")
    ap.add_argument("--every", type=float, default=10.0, help="one row every this many minutes of data")
    ap.add_argument("--recordings", nargs="*", default=None,
                    help=f"recording folders or .kcap files (default: {', '.join(DEFAULT_RECORDINGS)} in "
                         "../shared/recordings)")
    ap.add_argument("--calibration", type=Path, default=None,
                    help="calibration file (default: self-calibrate)")
    ap.add_argument("--csv", type=Path, default=None, help="also write the refined angles to this new CSV")
    ap.add_argument("--json", type=Path, default=None, help="write the rows and the summary to this file")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    from kinestream.estimator.streaming import StreamingEstimator, StreamingOptions
    from kinestream.listeners import CsvListener
    from kinestream.pipeline import Pipeline

    names = args.recordings or [str(SHARED / n) for n in DEFAULT_RECORDINGS]
    paths = []
    for n in names:
        p = Path(n)
        p = p / "recording.kcap" if p.is_dir() else p
        if not p.exists():
            print(f"soak: {p} not found (pass --recordings)", file=sys.stderr)
            return 2
        paths.append(p)
    statics = None
    if args.calibration is not None:
        from kinestream.estimator.calibration import load_calibration

        statics = load_calibration(args.calibration).statics
    source = LoopedRecordings(paths, args.hours)
    monitor = SoakMonitor(source, args.every * 60.0)
    listeners: list[Listener] = [monitor]
    if args.csv is not None:
        listeners.append(CsvListener(args.csv))
    pipe = Pipeline(source, StreamingEstimator(StreamingOptions(), statics), listeners, health_every_s=5.0)
    monitor.pipeline = pipe
    print(f"soak: {args.hours:g} h of data from {', '.join(p.parent.name for p in paths)} (looped), "
          f"one row per {args.every:g} min of data")
    try:
        st = pipe.run()
    except KeyboardInterrupt:
        print("soak: interrupted", file=sys.stderr)
        st = pipe.stats
    monitor.row(source.t_s)
    summary = summarise(monitor.rows)
    print(f"{st.data_s / 3600:.2f} h of data in {st.wall_s / 60:.1f} min (real-time factor {st.rtf():.3f}); "
          f"{st.samples} samples, {st.steps} grid steps, {st.refined} refined / {st.live} live records")
    for line in summary:
        print(line)
    if args.json is not None:
        args.json.write_text(json.dumps({"rows": monitor.rows, "summary": summary,
                                         "rtf": st.rtf(), "wall_s": st.wall_s}, indent=1))
    return 0
