"""``python -m kinestream.bench zenoh``: publish -> receive latency of angle messages on loopback.

Two processes: this one runs a :class:`~kinestream.zenoh_io.BoxPublisher` in router mode (as the
box does), a child process subscribes as a Zenoh client (as a monitor does). Each message carries
``time_s = time.monotonic()`` taken just before ``publish_angles``; the subscriber subtracts it from
its own ``time.monotonic()`` on receipt (CLOCK_MONOTONIC is shared by all processes of a host), so
the figure includes the queue hand-off, serialisation, Zenoh and the subscriber's callback thread.

Options: ``--count N`` (messages, default 1000), ``--rate HZ`` (default 100), ``--transport unix|tcp``,
``--port P`` (tcp, default 27450).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from kinestream.records import JointAngles
from kinestream.zenoh_io import (
    PACKED_SIZE,
    BoxKeys,
    BoxPublisher,
    ZenohError,
    ZenohSettings,
    angles_payload,
    decode_angles,
    dumps,
    open_client,
)

BOX = "bench"


def _subscriber(connect: str, count: int, timeout_s: float) -> int:
    deadline = time.monotonic() + 10
    while True:
        try:
            session = open_client([connect])
            break
        except ZenohError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    keys = BoxKeys("kinestream", BOX)
    lat: dict[str, list[float]] = {"json": [], "packed": []}
    done = threading.Event()

    def handler(fmt: str):
        def on_sample(sample) -> None:
            now = time.monotonic()
            doc = decode_angles(sample.payload.to_bytes(), BOX)
            lat[fmt].append(now - doc["time_s"])
            if all(len(v) >= count for v in lat.values()):
                done.set()
        return on_sample

    try:
        session.declare_subscriber(keys.angles_live, handler("json"))
        session.declare_subscriber(keys.angles_for("live", packed=True), handler("packed"))
        print("READY", flush=True)
        done.wait(timeout_s)
    finally:
        session.close()
    print(json.dumps(lat), flush=True)
    return 0


def _pct(v: np.ndarray, q: float) -> str:
    return f"{np.percentile(v, q):.3f}" if len(v) else "-"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m kinestream.bench zenoh",
                                 description="Publish -> receive latency of angles, 2 processes, loopback.")
    ap.add_argument("--count", type=int, default=1000, help="messages per payload format")
    ap.add_argument("--rate", type=float, default=100.0, help="messages per second")
    ap.add_argument("--transport", choices=("unix", "tcp"), default="unix", help="loopback transport")
    ap.add_argument("--port", type=int, default=27450, help="tcp port on 127.0.0.1")
    ap.add_argument("--role", choices=("publisher", "subscriber"), default="publisher",
                    help=argparse.SUPPRESS)
    ap.add_argument("--connect", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role == "subscriber":
        return _subscriber(args.connect, args.count, timeout_s=args.count / args.rate + 20)

    with tempfile.TemporaryDirectory(prefix="ksb") as tmp:
        ep = (f"unixsock-stream/{Path(tmp) / 'z.sock'}" if args.transport == "unix"
              else f"tcp/127.0.0.1:{args.port}")
        # start the subscriber before any session exists here (Zenoh is not fork-safe); it retries
        sub = subprocess.Popen([sys.executable, "-m", "kinestream.bench", "zenoh", "--role", "subscriber",
                                "--connect", ep, "--count", str(args.count), "--rate", str(args.rate)],
                               stdout=subprocess.PIPE, text=True)
        settings = ZenohSettings(mode="router", listen=[ep], binary_angles=True, queue_size=4096)
        calls = []
        with BoxPublisher(settings, BOX) as pub:
            if sub.stdout.readline().strip() != "READY":
                print("subscriber did not start", file=sys.stderr)
                return 1
            time.sleep(0.5)  # let the subscriptions reach the publisher
            ang = np.linspace(-40, 60, 18)
            period = 1.0 / args.rate
            next_t = time.monotonic()
            for _ in range(args.count):
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
                a = JointAngles(t_s=time.monotonic(), angles_deg=ang, stage="live")
                t0 = time.monotonic()
                pub.publish_angles(a)
                calls.append(time.monotonic() - t0)
            out, _ = sub.communicate(timeout=30)
            stats = pub.stats
        lat = json.loads(out.strip().splitlines()[-1])
    json_size = len(dumps(angles_payload(JointAngles(0.0, ang, stage="live"), BOX, 1, 0.0)))
    print(f"Zenoh publish -> receive latency, 2 processes, {args.transport} loopback, {args.rate:g} Hz, "
          f"router (box) -> client (subscriber)")
    print(f"{'payload':<8} {'bytes':>6} {'sent':>6} {'recv':>6} {'p50 ms':>8} {'p95 ms':>8} {'p99 ms':>8} "
          f"{'max ms':>8}")
    for fmt, size in (("json", json_size), ("packed", PACKED_SIZE)):
        v = np.asarray(lat[fmt]) * 1e3
        print(f"{fmt:<8} {size:>6} {args.count:>6} {len(v):>6} {_pct(v, 50):>8} {_pct(v, 95):>8} "
              f"{_pct(v, 99):>8} {(f'{v.max():.3f}' if len(v) else '-'):>8}")
    c = np.asarray(calls) * 1e6
    print(f"publish_angles call (pipeline thread): p50 {np.percentile(c, 50):.1f} us, "
          f"p99 {np.percentile(c, 99):.1f} us, max {c.max():.1f} us; dropped {stats.dropped}, "
          f"errors {stats.errors}")
    return 0
