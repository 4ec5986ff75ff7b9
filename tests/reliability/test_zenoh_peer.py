"""A Zenoh peer that vanishes (kill -9 of a subscriber process) never blocks or breaks the box side.

The box publisher (router mode, listening on a private unix socket, multicast scouting off) keeps
publishing 200 Hz angles while a subscriber process connects, receives, and is killed with SIGKILL.
Publishing never blocks on the network (a blocked put would wait for the peer's lease, 1 s; calls
take microseconds, with a few milliseconds at worst when the interpreter switches threads), no
error is counted, and a new subscriber that connects afterwards receives the stream again.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time

import numpy as np
import pytest

from kinestream.records import JointAngles
from kinestream.zenoh_io import BoxPublisher, ZenohSettings

SUBSCRIBER = textwrap.dedent("""
    import sys, time
    from kinestream.zenoh_io import open_client
    session = open_client([sys.argv[1]])
    count = [0]
    def on(sample):
        count[0] += 1
        if count[0] in (1, 50):
            print(count[0], flush=True)
    sub = session.declare_subscriber(sys.argv[2], on)
    print("ready", flush=True)
    while True:
        time.sleep(0.1)
""")


@pytest.fixture
def endpoint():
    d = tempfile.mkdtemp(prefix="kr", dir="/tmp")
    yield f"unixsock-stream/{d}/z.sock"
    shutil.rmtree(d, ignore_errors=True)


def _subscriber(endpoint: str, key: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint, key], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout.readline().strip() == "ready"
    return proc


def _publish_for(pub: BoxPublisher, seconds: float, t0: float, calls: list[float]) -> float:
    """Publish 200 Hz angles for ``seconds``; returns the next output time. Call durations go to
    ``calls`` (s)."""
    t = t0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        a = JointAngles(t, np.linspace(-10, 10, 18), stage="refined")
        c0 = time.perf_counter()
        pub.publish_angles(a)
        calls.append(time.perf_counter() - c0)
        t += 0.005
        time.sleep(0.005)
    return t


def test_vanished_subscriber_does_not_disturb_the_publisher(endpoint):
    settings = ZenohSettings(listen=[endpoint], multicast_scouting=False, lease_ms=1000)
    calls: list[float] = []
    with BoxPublisher(settings, "soakbox") as pub:
        key = pub.keys.angles
        first = _subscriber(endpoint, key)
        try:
            t = _publish_for(pub, 1.5, 0.0, calls)
            assert first.stdout.readline().strip() == "1"
            assert first.stdout.readline().strip() == "50"
            first.send_signal(signal.SIGKILL)
            first.wait(5)
        finally:
            if first.poll() is None:
                first.kill()
        # The peer is gone without closing its session: keep publishing through its lease time.
        t = _publish_for(pub, 2.0, t, calls)
        second = _subscriber(endpoint, key)
        try:
            _publish_for(pub, 1.5, t, calls)
            assert second.stdout.readline().strip() == "1"
            assert second.stdout.readline().strip() == "50"
        finally:
            second.kill()
            second.wait(5)
        stats = pub.stats
    assert stats.errors == 0 and stats.published > 300
    calls_ms = np.array(calls) * 1e3
    assert np.median(calls_ms) < 0.2 and calls_ms.max() < 100.0


def test_publisher_without_any_peer_never_blocks(endpoint):
    """No subscriber at all (the UI was never started): publishing is skipped cheaply."""
    calls: list[float] = []
    with BoxPublisher(ZenohSettings(listen=[endpoint]), "lonely") as pub:
        _publish_for(pub, 0.5, 0.0, calls)
        stats = pub.stats
    assert stats.errors == 0 and stats.dropped == 0
    assert np.median(np.array(calls) * 1e3) < 0.2 and max(calls) < 0.1

