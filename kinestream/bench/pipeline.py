"""Budgets of the streaming pipeline: real-time factor per stage, latency, memory, drift, accuracy.

``python -m kinestream.bench pipeline [--recording KCAP] [--calibration JSON] [--sections ...]``

Sections (all print tables; nothing is asserted):

* ``rtf`` — the recording at ``--speed max``: CPU time per stage (drivers, fusion, smoother, output)
  divided by data time, plus the wall-clock factor (which includes other processes on the core).
* ``latency`` — the first ``--latency-s`` seconds at ``--speed 1.0``, paced as ``kinestream run
  --speed 1.0`` (``StreamingOptions.realtime``): sample arrival → live angles handed to the outputs
  (p50/p95/max), the same for refined angles against the window lag, and the data time from which
  live angles flow.
* ``home`` — a simulated home recording of ``--home-min`` minutes (subject seed fixed): RSS sampled
  every minute of data (start after warm-up, end, growth), and the slope of the refined hip
  rotation error against the simulator's truth (°/min, per side).
* ``accuracy`` — refined and live angles against ``kinestream solve`` output (``--solve-csv``) and the
  recording's ``truth.csv`` when present: relative/absolute RMSE tables.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import math
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from kinestream.angles_file import read_angle_csv
from kinestream.bench import DEFAULT_RECORDING
from kinestream.conventions import ANGLE_COLUMNS
from kinestream.estimator.streaming import StreamingEstimator, StreamingOptions
from kinestream.evaluate import angle_errors, format_table
from kinestream.listeners import CallbackListener
from kinestream.pacing import paced
from kinestream.pipeline import STAGES, Pipeline
from kinestream.records import CalibrationState
from kinestream.sources import open_recording

log = logging.getLogger(__name__)


class _Collect:
    """Angles to CSV files (so the benchmark itself holds no growing arrays) and RSS samples:
    (data time s, RSS MB, whether a mounting check had completed by then)."""

    def __init__(self, folder: Path, rss_every_s: float = 60.0) -> None:
        import psutil

        from kinestream.listeners import CsvListener

        self.csv = {st: CsvListener(folder / f"{st}.csv", stage=st) for st in ("live", "refined")}
        self.rss: list[tuple[float, float, bool]] = []
        self.checked = lambda: False  # set to the estimator's "a mounting check has completed"
        self._rss_every = rss_every_s
        self._next_rss = 0.0
        self._proc = psutil.Process()

    def listeners(self) -> list:
        return [*self.csv.values(), CallbackListener(self._on_angles)]

    def _on_angles(self, a) -> None:
        if a.stage == "refined" and a.t_s >= self._next_rss:
            self._next_rss = a.t_s + self._rss_every
            self.rss.append((a.t_s, self._proc.memory_info().rss / 1e6, self.checked()))

    def arrays(self, stage: str) -> tuple[np.ndarray, np.ndarray]:
        return read_angle_csv(self.csv[stage].path)


def _statics(calibration: Path | None):
    if calibration is None:
        return None
    from kinestream.estimator.calibration import load_calibration

    return load_calibration(calibration).statics


def _run(source, calibration: Path | None, opts: StreamingOptions, rss_every_s: float = 60.0):
    col = _Collect(Path(tempfile.mkdtemp(prefix="ks_bench")), rss_every_s)
    statics = _statics(calibration)
    est = StreamingEstimator(opts, statics, CalibrationState.CALIBRATED)
    col.checked = lambda: est.recalibration_health()["check_cpu_s"] > 0.0
    pipe = Pipeline(source, est, col.listeners(), health_every_s=5.0)
    st = pipe.run()
    return st, col, est


def _print_rtf(name: str, st, est) -> None:
    print(f"\n== real-time factor: {name} ({st.data_s:.1f} s of data, {st.samples} samples, "
          f"grid {est.rate_hz:.0f} Hz, {est.opts.keyframe_rate_hz:.0f} keyframes/s) ==")
    print(f"{'stage':10s} {'CPU s':>8s} {'RTF':>7s}")
    for s in STAGES:
        print(f"{s:10s} {st.stage_s[s]:8.2f} {st.rtf(s):7.3f}")
    print(f"{'total':10s} {sum(st.stage_s.values()):8.2f} {st.rtf():7.3f}   (goal <= 0.25, stretch 0.1)")
    print(f"process CPU {st.cpu_s:.1f} s -> {st.cpu_s / max(st.data_s, 1e-9):.3f}; wall {st.wall_s:.1f} s -> "
          f"{st.wall_s / max(st.data_s, 1e-9):.3f} (wall includes other processes on the core)")
    print(f"warm-up: {est.warmup_data_s:.1f} s of data, {est.warmup_runtime_s:.2f} s CPU+wall; smoother "
          f"updates {est.updates}, re-anchors {est.restarts}, numerical failures {est.failures}")


def _accuracy(col: _Collect, ref_csv: Path | None, truth_csv: Path | None) -> None:
    for label, path in (("kinestream solve", ref_csv), ("truth", truth_csv)):
        if path is None or not Path(path).is_file():
            continue
        tr, ar = read_angle_csv(path)
        for stage in ("refined", "live"):
            t, a = col.arrays(stage)
            if not len(t):
                continue
            print(f"\n== {stage} vs {label} ({path}) ==")
            print(format_table(angle_errors(t, a, tr, ar)))


def _hip_rotation_drift(col: _Collect, truth_csv: Path, skip_s: float) -> dict[str, float]:
    tr, ar = read_angle_csv(truth_csv)
    t, a = col.arrays("refined")
    out = {}
    for side in ("r", "l"):
        i = ANGLE_COLUMNS.index(f"hip_rotation_{side}")
        est = np.interp(tr, t, a[:, i], left=np.nan, right=np.nan)
        err = est - ar[:, i]
        ok = np.isfinite(err) & (tr >= skip_s)
        if ok.sum() < 10:
            out[side] = math.nan
            continue
        # 1-s means so the slope is not dominated by within-stride error
        sec = np.floor(tr[ok]).astype(int)
        e = np.bincount(sec - sec[0], weights=err[ok]) / np.maximum(np.bincount(sec - sec[0]), 1)
        ts = np.arange(len(e)) + sec[0]
        out[side] = float(np.polyfit(ts / 60.0, e, 1)[0])
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m kinestream.bench pipeline",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--recording", type=Path, default=DEFAULT_RECORDING,
                    help="recording folder (recording.kcap [+ truth.csv]) or a .kcap file")
    ap.add_argument("--calibration", type=Path, default=None, help="calibration file (else self-calibrate)")
    ap.add_argument("--solve-csv", type=Path, default=None, help="'kinestream solve' output to compare with")
    ap.add_argument("--sections", nargs="+", default=["rtf", "latency", "accuracy"],
                    choices=["rtf", "latency", "home", "accuracy"])
    ap.add_argument("--latency-s", type=float, default=120.0,
                    help="data seconds replayed at speed 1.0 (self-calibrating, live angles start after "
                         "the 30 s warm-up, its refinement and the catch-up: ~80 s)")
    ap.add_argument("--home-min", type=float, default=30.0, help="simulated home recording length, min")
    ap.add_argument("--selfcal-s", type=float, default=StreamingOptions.selfcal_s)
    ap.add_argument("--lag-s", type=float, default=4.0)
    ap.add_argument("--keyframe-hz", type=float, default=5.0)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    rec = args.recording
    kcap = rec / "recording.kcap" if rec.is_dir() else rec
    truth = kcap.parent / "truth.csv"
    opts = StreamingOptions(selfcal_s=args.selfcal_s, lag_s=args.lag_s, keyframe_rate_hz=args.keyframe_hz)
    print(f"streaming options: lag {opts.lag_s} s + marginalisation blocks of {opts.marginalize_every_s} s, "
          f"{opts.keyframe_rate_hz} keyframes/s, iSAM2 relinearise > {opts.relinearize_threshold} every "
          f"{opts.relinearize_skip} updates; calibration "
          f"{args.calibration or 'self (' + str(opts.selfcal_s) + ' s)'}")
    if "rtf" in args.sections or "accuracy" in args.sections:
        st, col, est = _run(open_recording(kcap), args.calibration, opts)
        _print_rtf(str(kcap), st, est)
        if "accuracy" in args.sections:
            _accuracy(col, args.solve_csv, truth if truth.is_file() else None)
    if "latency" in args.sections:
        src = open_recording(kcap)
        limited = itertools.takewhile(lambda s, T=args.latency_s: not (s.t_s > T), src)
        # paced like `kinestream run --speed 1.0`: the warm-up's backlog is caught up a few steps at
        # a time, not in one long call that would hold the newest sample's live angles back
        st, col, est = _run(paced(limited, 1.0), args.calibration, replace(opts, realtime=True))
        lat = st.latency_ms
        lag = opts.lag_s + 1.0 / opts.keyframe_rate_hz  # the oldest block leaves at the keyframe after lag_s
        print(f"\n== latency at --speed 1.0 ({st.data_s:.1f} s of data; "
              f"warm-up {est.warmup_data_s:.1f} s) ==")
        print(f"live     p50 {lat['live_p50']} ms  p95 {lat['live_p95']} ms  max {lat['live_max']} ms"
              "   (goal p95 <= 150 ms, stretch 100 ms)")
        print(f"refined  p50 {lat['refined_p50']} ms  p95 {lat['refined_p95']} ms  "
              f"max {lat['refined_max']} ms"
              f"   (window lag {lag:.1f} s; goal <= lag + 0.5 s)")
        print("(latency windows hold the newest 2000 records, i.e. the end of the run, after the warm-up)")
        t_live, _ = col.arrays("live")
        t_refined, _ = col.arrays("refined")  # from the first sample on
        first = (f"{t_live[0] - t_refined[0]:.1f} s" if len(t_live) and len(t_refined)
                 else "never, in this run")
        print(f"live angles from {first} of data on (warm-up, the wait for its refinement and the "
              f"catch-up of the buffered steps, {opts.catchup_steps} per arriving step)")
    if "home" in args.sections:
        from kinestream.sim import simulate, write_recording
        from kinestream.sim.simulator import MAX_DURATION_S

        dur = min(MAX_DURATION_S, args.home_min * 60.0)
        with tempfile.TemporaryDirectory(prefix="ks_home") as d:
            t0 = time.perf_counter()
            sim = simulate("home", dur, seed=11, subject_seed=1)
            write_recording(sim, d)
            del sim
            print(f"\n(simulated {dur / 60:.0f} min home recording in {time.perf_counter() - t0:.0f} s)")
            st, col, est = _run(open_recording(Path(d) / "recording.kcap"), args.calibration, opts)
            _print_rtf(f"simulated home {dur / 60:.0f} min", st, est)
            drift = _hip_rotation_drift(col, Path(d) / "truth.csv", skip_s=opts.selfcal_s + 10.0)
            print(f"\n== heading drift: slope of the refined hip rotation error ==\n"
                  f"right {drift['r']:+.4f} deg/min, left {drift['l']:+.4f} deg/min   (goal |slope| <= 0.1)")
            rss = col.rss
            if rss:
                # warm-up: the first 2 min and the first mounting check (its background
                # identification allocates its working memory once)
                warm = [r for r in rss if r[0] >= 120.0 and r[2]] or rss
                print("\n== memory (RSS, MB, sampled every 60 s of data) ==")
                print("t_min  " + " ".join(f"{r[0] / 60:6.1f}" for r in rss))
                print("rss_mb " + " ".join(f"{r[1]:6.1f}" for r in rss))
                print("checked" + " ".join(f"{'yes' if r[2] else 'no':>6s}" for r in rss))
                print(f"after warm-up (2 min and the first mounting check): start {warm[0][1]:.1f} MB "
                      f"at {warm[0][0] / 60:.1f} min, end "
                      f"{warm[-1][1]:.1f} MB at {warm[-1][0] / 60:.1f} min, growth "
                      f"{warm[-1][1] - warm[0][1]:+.1f} MB (goal < 5 MB)")
    return 0
