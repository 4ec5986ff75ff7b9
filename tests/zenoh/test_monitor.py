"""``kinestream monitor`` against a fake box process, and its state/rendering without a network."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import pytest
from fake_box import FakeBox, synthetic_angles
from rich.console import Console

from kinestream.cli.monitor import MonitorState, render
from kinestream.zenoh_io import angles_payload, dumps, pack_angles


def _monitor(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kinestream", "monitor", *args], capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, "NO_COLOR": "1", "COLUMNS": "140"})


@pytest.fixture(scope="module")
def held_box():
    """One fake box for the monitor tests: 30 steps published, then it stays alive."""
    d = tempfile.mkdtemp(prefix="kzm", dir="/tmp")
    endpoint = f"unixsock-stream/{d}/z.sock"
    box = FakeBox("--listen", endpoint, "--count", "30", "--hold")
    try:
        box.expect("READY")
        box.done()
        yield endpoint
    finally:
        box.stop()
        shutil.rmtree(d, ignore_errors=True)


def test_monitor_once_shows_angles_health_sensors(held_box):
    endpoint = held_box
    r = _monitor("--connect", endpoint, "--box", "box1", "--once")
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "box box1" in out and "ALIVE" in out and "calibration: provisional" in out
    rows = {line.split("│")[1].strip(): [c.strip() for c in line.split("│")[2:-1]]
            for line in out.splitlines() if line.startswith("│ ") and line.count("│") == 8}
    # step 30: angle k = k + 0.3 (refined) / k + 0.8 (live); knee_rotation_l NaN; hip_rotation_r unobservable
    assert rows["knee flexion"] == ["3.8", "3.3", "0.4", "12.8", "12.3", "1.3"]
    assert rows["hip rotation"][:2] == ["2.8*", "2.3*"]
    assert rows["knee rotation"][3:5] == ["—", "—"]
    assert "smoother" in out and "700.0" in out
    assert "foot_l" in out and " NO " in out


def test_monitor_duration_without_box_flag_finds_the_only_box(held_box):
    r = _monitor("--connect", held_box, "--duration", "0.6")
    assert r.returncode == 0, r.stderr
    assert "box box1" in r.stdout and "joint angles" in r.stdout


def test_monitor_box_not_found(held_box):
    r = _monitor("--connect", held_box, "--box", "nosuchbox", "--once", "--timeout", "1")
    assert r.returncode != 0
    assert "box 'nosuchbox' not found" in r.stderr and "alive boxes: box1" in r.stderr
    assert "Traceback" not in r.stderr and r.stderr.count("\n") == 1


def test_monitor_without_router(endpoint):
    r = _monitor("--connect", endpoint, "--once")
    assert r.returncode != 0
    assert "no Zenoh router or box answers at" in r.stderr and "Traceback" not in r.stderr


def test_state_ingest_and_render_offline():
    st = MonitorState("b7")
    a = synthetic_angles(4, 10.0, "refined")
    st.ingest("kinestream/b7/angles", dumps(angles_payload(a, "b7", 4, 0.0)), now=1.0)
    st.ingest("kinestream/b7/angles/live", pack_angles(synthetic_angles(5, 10.0, "live"), 5, 0.0), now=1.0)
    st.ingest("kinestream/b7/imu/shank_r/status", json.dumps({"connected": False, "rate_hz": 0.0}).encode())
    st.ingest("kinestream/b7/health", b"{not json")
    st.ingest("kinestream/b7/angles", b"\x00garbage")
    st.ingest("kinestream/other/health", json.dumps({"uptime_s": 5}).encode())  # another box: ignored
    assert st.bad_payloads == 2 and st.health is None
    assert st.angles["refined"]["seq"] == 4 and st.angles["live"]["seq"] == 5
    assert np.isclose(st.angles["live"]["angles_deg"]["hip_flexion_r"], 10.55, atol=1e-4)
    assert st.imu["shank_r"]["connected"] is False
    st.set_alive(False, now=2.0)
    console = Console(width=140, record=True, file=io.StringIO())
    console.print(render(st, "tcp/127.0.0.1:7447", now=12.0))
    text = console.export_text()
    assert "OFFLINE for 10 s" in text and "malformed messages ignored: 2" in text
