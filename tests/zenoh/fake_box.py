"""A stand-in box for the Zenoh tests: drives BoxPublisher with synthetic angles in its own process.

Protocol: prints ``READY`` once the session is open and the state documents are set; with
``--wait-go`` it then waits for a ``go`` line on stdin; after publishing it prints
``DONE {json}`` (publish-call timings and publisher stats). With ``--hold`` it keeps running until
stdin closes or it is killed. :class:`FakeBox` (used by the tests) starts it and speaks this protocol.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from kinestream.conventions import ANGLE_COLUMNS, SEGMENTS
from kinestream.health import StageHealth, health_snapshot, imu_status
from kinestream.records import CalibrationState, JointAngles
from kinestream.zenoh_io import BoxPublisher, ZenohSettings

NAN_COLUMN = "knee_rotation_l"  #: always NaN (not estimated)
UNOBSERVABLE_COLUMN = "hip_rotation_r"  #: observable False
ROOT = Path(__file__).resolve().parents[2]


def synthetic_angles(i: int, offset: float, stage: str) -> JointAngles:
    """Step ``i``: angle k = offset + k + 0.01 i (+0.5 for live), std k = 0.1 (k + 1)."""
    ang = offset + np.arange(18.0) + 0.01 * i + (0.5 if stage == "live" else 0.0)
    ang[ANGLE_COLUMNS.index(NAN_COLUMN)] = np.nan
    obs = np.ones(18, dtype=bool)
    obs[ANGLE_COLUMNS.index(UNOBSERVABLE_COLUMN)] = False
    return JointAngles(t_s=0.01 * i, angles_deg=ang, std_deg=0.1 * (np.arange(18.0) + 1), observable=obs,
                       stage=stage, calibration=CalibrationState.PROVISIONAL)


class FakeBox:
    """A ``fake_box.py`` subprocess with line-based handshakes over stdin/stdout."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__)), *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True, cwd=ROOT, env={**os.environ, "NO_COLOR": "1"},
        )
        self._lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(line.rstrip("\n"))

    def expect(self, word: str, timeout: float = 15.0) -> str:
        """Wait for a stdout line starting with ``word``; return the rest of it."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or self.proc.poll() is not None and self._lines.empty():
                err = self.proc.stderr.read() if self.proc.poll() is not None else ""
                raise AssertionError(f"fake box did not say {word} (rc={self.proc.poll()}): {err[-2000:]}")
            try:
                line = self._lines.get(timeout=min(left, 0.1))
            except queue.Empty:
                continue
            if line.startswith(word):
                return line[len(word):].strip()

    def go(self) -> None:
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()

    def done(self, timeout: float = 30.0) -> dict:
        return json.loads(self.expect("DONE", timeout))

    def kill9(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(5)

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()  # ends --hold
                self.proc.wait(1)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait(5)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--box", default="box1")
    ap.add_argument("--mode", default="router")
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--prefix", default="kinestream")
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--period", type=float, default=0.002)
    ap.add_argument("--offset", type=float, default=0.0)
    ap.add_argument("--binary", action="store_true")
    ap.add_argument("--wait-go", action="store_true")
    ap.add_argument("--hold", action="store_true")
    ap.add_argument("--stages", default="refined,live")
    args = ap.parse_args(argv)
    settings = ZenohSettings.from_table(
        {"mode": args.mode, "listen": args.listen, "connect": args.connect, "prefix": args.prefix,
         "binary_angles": args.binary, "lease_ms": 2000}, args.box)
    stages = args.stages.split(",")
    with BoxPublisher(settings, args.box) as pub:
        pub.set_configuration({"box_id": args.box, "offset": args.offset})
        pub.set_calibration({"state": "provisional", "source": "fake_box"})
        for k, seg in enumerate(SEGMENTS):
            pub.publish_imu_status(seg, imu_status(connected=seg != "foot_l", rate_hz=100.0 + k, errors=k))
        print("READY", flush=True)
        if args.wait_go:
            sys.stdin.readline()
        calls = []
        t_start = time.perf_counter()
        for i in range(1, args.count + 1):
            for stage in stages:
                a = synthetic_angles(i, args.offset, stage)
                t0 = time.perf_counter()
                pub.publish_angles(a)
                calls.append(time.perf_counter() - t0)
            if i % 10 == 0:
                pub.publish_health(health_snapshot(
                    uptime_s=i * 0.01, calibration="provisional",
                    stages={"drivers": StageHealth(rate_hz=700.0, queue_depth=1, queue_capacity=64),
                            "smoother": StageHealth(rate_hz=100.0, latency_ms=4.0)},
                    latency_ms={"live_p50": 5.0}, dropped={"samples": 0}))
            time.sleep(args.period)
        wall = time.perf_counter() - t_start
        time.sleep(0.2)  # let the worker drain before reporting
        st = pub.stats
        print("DONE " + json.dumps({
            "calls": len(calls), "call_total_s": sum(calls), "call_max_s": max(calls), "wall_s": wall,
            "published": st.published, "dropped": st.dropped, "skipped": st.skipped, "errors": st.errors,
            "queue_depth": st.queue_depth}), flush=True)
        if args.hold:
            sys.stdin.read()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
