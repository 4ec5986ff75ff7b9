"""Health snapshot helpers and sd_notify against a fake NOTIFY_SOCKET."""

from __future__ import annotations

import os
import socket

import pytest

from kinestream.health import (
    LatencyWindow,
    ProcessMeter,
    RateMeter,
    StageHealth,
    health_problems,
    health_snapshot,
    imu_status,
)
from kinestream.systemd import Watchdog, sd_notify, watchdog_interval_s


def test_health_snapshot_document():
    doc = health_snapshot(
        uptime_s=12.345, calibration="provisional",
        stages={"fusion": StageHealth(rate_hz=699.96, queue_depth=3, queue_capacity=256, latency_ms=0.4),
                "smoother": {"rate_hz": 12.8, "queue_depth": 0, "dropped": 0}},
        latency_ms={"live_p50": 11.0, "live_p95": float("nan")}, dropped={"samples": 2},
        sensors={"pelvis": imu_status(connected=True, rate_hz=100.0, errors=1, port="/dev/x")},
        process=ProcessMeter())
    assert doc["uptime_s"] == 12.3 and doc["calibration"] == "provisional"
    assert doc["stages"]["fusion"] == {"rate_hz": 699.96, "queue_depth": 3, "queue_capacity": 256,
                                       "latency_ms": 0.4, "dropped": 0}
    assert doc["latency_ms"] == {"live_p50": 11.0, "live_p95": None}
    assert doc["sensors"]["pelvis"] == {"connected": True, "rate_hz": 100.0, "errors": 1, "port": "/dev/x"}
    assert doc["process"]["rss_mb"] > 1 and doc["process"]["threads"] >= 1
    published = {"schema": "kinestream-health/1", "box": "b", "utc": "2026-01-01T00:00:00.000Z", **doc}
    assert health_problems(published) == []
    assert any("schema" in p for p in health_problems(doc))
    bad = {**published, "calibration": "maybe", "stages": {"x": {"rate_hz": 1}}}
    assert len(health_problems(bad)) == 2
    with pytest.raises(ValueError):
        health_snapshot(uptime_s=1, calibration="maybe", stages={})


def test_rate_meter_and_latency_window():
    m = RateMeter(window_s=2.0)
    for k in range(400):
        m.tick(now=10.0 + k * 0.01)  # 100 Hz for 4 s
    assert m.rate_hz(now=14.0) == pytest.approx(100.0, abs=1.0)
    assert m.rate_hz(now=20.0) == 0.0 and m.total == 400
    w = LatencyWindow(size=100)
    assert w.percentiles_ms() == {"p50": None, "p95": None, "max": None}
    for k in range(1, 201):
        w.add(k / 1000)  # only the last 100 (101..200 ms) are kept
    p = w.percentiles_ms("live_")
    assert p["live_p50"] == pytest.approx(150.5, abs=0.01) and p["live_max"] == 200.0
    assert p["live_p95"] == pytest.approx(195.05, abs=0.01)


@pytest.fixture
def notify_socket(tmp_path, monkeypatch):
    path = str(tmp_path / "notify.sock")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    srv.settimeout(2)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    yield srv
    srv.close()


def test_sd_notify_sends_datagrams(notify_socket):
    assert sd_notify("READY=1\nSTATUS=streaming 7 IMUs")
    assert notify_socket.recv(4096) == b"READY=1\nSTATUS=streaming 7 IMUs"


def test_sd_notify_abstract_socket(monkeypatch):
    name = f"kinestream-test-{os.getpid()}"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind("\0" + name)
    srv.settimeout(2)
    try:
        monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        assert sd_notify("WATCHDOG=1")
        assert srv.recv(64) == b"WATCHDOG=1"
    finally:
        srv.close()


def test_sd_notify_is_a_no_op_without_systemd(monkeypatch, tmp_path):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert sd_notify("READY=1") is False
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "absent.sock"))
    assert sd_notify("READY=1") is False  # unreachable: logged, not raised


def test_watchdog_interval_and_rate_limit(notify_socket, monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "10000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert watchdog_interval_s() == 10.0
    wd = Watchdog()
    sent = [wd.kick(now=t) for t in (100.0, 101.0, 104.9, 105.0, 106.0, 110.1)]
    assert sent == [True, False, False, True, False, True]
    assert [notify_socket.recv(64) for _ in range(3)] == [b"WATCHDOG=1"] * 3
    monkeypatch.setenv("WATCHDOG_PID", "1")  # someone else's watchdog
    assert watchdog_interval_s() is None and Watchdog().kick(now=0.0) is False
    monkeypatch.delenv("WATCHDOG_USEC")
    assert watchdog_interval_s() is None
