"""Publisher and subscriber in separate processes over loopback: payloads, queryable, liveliness."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import zenoh
from fake_box import NAN_COLUMN, UNOBSERVABLE_COLUMN, synthetic_angles

from kinestream.conventions import ANGLE_COLUMNS, SEGMENTS, conventions_description
from kinestream.health import health_problems
from kinestream.zenoh_io import (
    PACKED_SIZE,
    SCHEMA_ANGLES,
    ZenohSettings,
    angles_array,
    angles_payload_problems,
    decode_angles,
)


def _drain(sub) -> list:
    out = []
    while (s := sub.try_recv()) is not None:
        out.append(s)
    return out


def _collect(sub, n: int, timeout: float = 5.0) -> list:
    got: list = []
    deadline = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        got += _drain(sub)
        time.sleep(0.01)
    return got


def _check_angles(docs: list[dict], stage: str, count: int, offset: float = 0.0) -> None:
    assert [d["seq"] for d in docs] == list(range(1, count + 1))
    nan_i = ANGLE_COLUMNS.index(NAN_COLUMN)
    for d in docs:
        assert angles_payload_problems(d) == []
        assert d["stage"] == stage and d["box"] == "box1" and d["calibration"] == "provisional"
        expect = synthetic_angles(d["seq"], offset, stage)
        assert d["time_s"] == pytest.approx(expect.t_s, abs=1e-6)
        got = angles_array(d)
        assert np.isnan(got[nan_i]) and d["angles_deg"][NAN_COLUMN] is None
        np.testing.assert_allclose(np.delete(got, nan_i), np.delete(expect.angles_deg, nan_i), atol=1e-3)
        assert d["quality"]["hip_r"]["observable"] == [True, True, False]
        assert d["quality"]["knee_l"]["std_deg"] == pytest.approx([1.3, 1.4, 1.5], abs=1e-3)
    assert UNOBSERVABLE_COLUMN == "hip_rotation_r"


def test_payload_schema_and_values(endpoint, fake_box, sessions):
    box = fake_box("--listen", endpoint, "--count", "50", "--binary", "--wait-go")
    box.expect("READY")
    c = sessions.client([endpoint])
    subs = {name: c.declare_subscriber(f"kinestream/box1/{name}", zenoh.handlers.FifoChannel(10_000))
            for name in ("angles", "angles/live", "angles/packed", "angles/live/packed", "health",
                         "imu/*/status", "calibration")}
    time.sleep(0.2)
    box.go()
    done = box.done()
    assert done["dropped"] == 0 and done["errors"] == 0
    got = {name: _collect(sub, 50) for name, sub in subs.items() if name.startswith("angles")}
    got.update({name: _drain(sub) for name, sub in subs.items() if not name.startswith("angles")})

    for name, stage in (("angles", "refined"), ("angles/live", "live")):
        samples = got[name]
        assert {str(s.encoding) for s in samples} == {f"application/json;{SCHEMA_ANGLES}"}
        _check_angles([json.loads(s.payload.to_bytes()) for s in samples], stage, 50)
        packed = got[name + "/packed"]
        assert all(len(s.payload.to_bytes()) == PACKED_SIZE for s in packed)
        pdocs = [decode_angles(s.payload.to_bytes(), "box1") for s in packed]
        _check_angles(pdocs, stage, 50)
        jsize = len(samples[0].payload.to_bytes())
        assert PACKED_SIZE * 5 < jsize, f"packed {PACKED_SIZE} B is not much smaller than JSON {jsize} B"

    health = [json.loads(s.payload.to_bytes()) for s in got["health"]]
    assert len(health) >= 1
    for h in health:
        assert health_problems(h) == []
        assert h["stages"]["drivers"]["rate_hz"] == 700.0 and h["stages"]["smoother"]["latency_ms"] == 4.0
        assert h["zenoh"]["dropped"] == 0
    # the statuses were sent before we subscribed; the queryable has them (tested below). None here is fine.
    cal = [json.loads(s.payload.to_bytes()) for s in got["calibration"]]
    assert all(d["calibration"]["source"] == "fake_box" for d in cal)


def _query(session, key: str) -> dict[str, dict]:
    return {str(r.ok.key_expr): json.loads(r.ok.payload.to_bytes()) for r in session.get(key, timeout=3.0)
            if r.ok is not None}


def test_queryable_answers_state(endpoint, fake_box, sessions):
    box = fake_box("--listen", endpoint, "--count", "30", "--offset", "3", "--hold")
    box.expect("READY")
    box.done()
    c = sessions.client([endpoint])
    replies = _query(c, "kinestream/box1/state/**")
    base = "kinestream/box1/state/"
    names = ("angles", "angles/live", "health", "imu", "calibration", "config", "conventions")
    assert set(replies) == {base + n for n in names}
    conv = replies[base + "conventions"]
    ref = conventions_description()
    assert conv["schema"] == ref["schema"] and conv["angle_columns"] == ref["angle_columns"]
    assert conv["signs"]["knee_l"] == {"flexion": -1.0, "adduction": -1.0, "rotation": -1.0}
    assert conv["payload_schemas"]["angles"] == SCHEMA_ANGLES and conv["angle_units"] == "deg"
    latest = replies[base + "angles"]
    assert latest["seq"] == 30
    assert latest["angles_deg"]["hip_flexion_r"] == pytest.approx(3 + 0.3, abs=1e-6)
    assert replies[base + "angles/live"]["angles_deg"]["hip_flexion_r"] == pytest.approx(3.8, abs=1e-6)
    assert replies[base + "config"]["config"] == {"box_id": "box1", "offset": 3.0}
    assert replies[base + "config"]["zenoh"]["mode"] == "router"
    assert replies[base + "calibration"]["calibration"] == {"state": "provisional", "source": "fake_box"}
    imu = replies[base + "imu"]["imu"]
    assert set(imu) == set(SEGMENTS)
    assert imu["foot_l"]["connected"] is False and imu["pelvis"]["connected"] is True
    assert imu["shank_l"]["rate_hz"] == 104.0 and imu["shank_l"]["errors"] == 4
    # a single name, and a wildcard over boxes
    assert list(_query(c, "kinestream/box1/state/config")) == [base + "config"]
    assert list(_query(c, "kinestream/*/state/calibration")) == [base + "calibration"]
    assert _query(c, "kinestream/otherbox/state/**") == {}


def test_liveliness_appears_and_disappears_on_kill9(endpoint, fake_box, sessions):
    """The test process is the router; the box connects to it as a client (the 'with a router' setup)."""
    hub = sessions.hub(ZenohSettings(mode="router", listen=[endpoint], lease_ms=2000))
    alive = hub.liveliness().declare_subscriber("kinestream/*/alive", zenoh.handlers.FifoChannel(100),
                                                history=True)
    angles = hub.declare_subscriber("kinestream/box1/angles", zenoh.handlers.FifoChannel(1000))
    box = fake_box("--mode", "client", "--connect", endpoint, "--count", "20", "--wait-go", "--hold")
    box.expect("READY")
    events = _collect(alive, 1)
    assert [(str(e.key_expr), e.kind) for e in events] == [("kinestream/box1/alive", zenoh.SampleKind.PUT)]
    time.sleep(0.2)  # let the box learn about the router's subscriber
    box.go()
    box.done()
    assert len(_collect(angles, 20)) == 20  # data flows box (client) -> router
    t_kill = time.monotonic()
    box.kill9()
    gone = []
    while time.monotonic() - t_kill < 5 and not gone:
        gone = [e for e in _drain(alive) if e.kind == zenoh.SampleKind.DELETE]
        time.sleep(0.005)
    latency = time.monotonic() - t_kill
    assert [str(e.key_expr) for e in gone] == ["kinestream/box1/alive"]
    assert latency < 2.5, f"DELETE took {latency:.2f} s"


def test_peer_mode_over_tcp_fixed_port(fake_box, sessions):
    """The box as a peer on a fixed loopback TCP port; a client subscribes to it directly."""
    ep = "tcp/127.0.0.1:27447"
    box = fake_box("--mode", "peer", "--listen", ep, "--count", "20", "--wait-go")
    box.expect("READY")
    c = sessions.client([ep])
    sub = c.declare_subscriber("kinestream/box1/angles/live", zenoh.handlers.FifoChannel(1000))
    time.sleep(0.2)
    box.go()
    box.done()
    docs = [json.loads(s.payload.to_bytes()) for s in _collect(sub, 20)]
    _check_angles(docs, "live", 20)


def test_no_cross_talk_between_boxes_on_other_endpoints(sock_dir, fake_box, sessions):
    """Two boxes with the same id on two private sockets: a client of one never sees the other."""
    ep_a, ep_b = f"unixsock-stream/{sock_dir}/a.sock", f"unixsock-stream/{sock_dir}/b.sock"
    a = fake_box("--listen", ep_a, "--count", "20", "--wait-go", "--stages", "refined")
    b = fake_box("--listen", ep_b, "--count", "20", "--wait-go", "--stages", "refined", "--offset", "100")
    a.expect("READY")
    b.expect("READY")
    c = sessions.client([ep_a])
    sub = c.declare_subscriber("kinestream/**", zenoh.handlers.FifoChannel(1000))
    time.sleep(0.2)
    a.go()
    b.go()
    a.done()
    b.done()
    time.sleep(0.2)
    docs = [json.loads(s.payload.to_bytes()) for s in _drain(sub)]
    angles = [d for d in docs if d.get("schema") == SCHEMA_ANGLES]
    _check_angles(angles, "refined", 20, offset=0.0)


def test_slow_subscriber_does_not_slow_the_pipeline(endpoint, fake_box, sessions):
    sleep_s = 0.02
    n = 500
    box = fake_box("--listen", endpoint, "--count", str(n), "--period", "0.001", "--wait-go",
                   "--stages", "refined")
    box.expect("READY")
    c = sessions.client([endpoint])
    received = []
    stopping = []

    def slow(sample):
        received.append(sample)
        if not stopping:
            time.sleep(sleep_s)

    c.declare_subscriber("kinestream/box1/angles", slow)
    time.sleep(0.2)
    box.go()
    done = box.done()
    stopping.append(True)
    backlog = n * sleep_s
    assert done["calls"] == n
    # the pipeline's publish calls took a tiny fraction of what the subscriber needs to consume
    assert done["call_total_s"] < 0.02 * backlog, done
    assert done["call_max_s"] < 5 * sleep_s, done  # one call never waits for the subscriber
    # the box ran at its own pace (about n ms), not the subscriber's (n * 20 ms)
    assert done["wall_s"] < 0.3 * backlog, done
    # the box's queue did not fill up behind the slow consumer
    assert done["queue_depth"] == 0 and done["dropped"] == 0, done
    assert len(received) < n  # the subscriber really was behind when the box had finished
