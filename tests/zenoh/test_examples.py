"""The examples/ scripts against a fake box process."""

from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _read_lines(proc: subprocess.Popen, n: int, timeout: float) -> list[str]:
    lines: list[str] = []
    deadline = time.monotonic() + timeout
    while len(lines) < n and time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 0.1)
        if ready:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
    assert len(lines) == n, f"example printed {lines!r} within {timeout} s"
    return lines


def test_knee_flexion_example_prints_values_and_stops_on_ctrl_c(endpoint, fake_box):
    box = fake_box("--listen", endpoint, "--count", "2000", "--period", "0.005")  # runs for ~10 s
    box.expect("READY")
    # Ctrl-C as in a terminal: a test run started in the background inherits SIGINT ignored, and
    # Python then installs no KeyboardInterrupt handler in the child
    ex = subprocess.Popen([sys.executable, str(EXAMPLES / "knee_flexion.py"), endpoint],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        lines = _read_lines(ex, 3, timeout=20.0)
        box.done(timeout=60.0)  # Ctrl-C once the box has gone silent (a blocked receive must not hang)
        ex.send_signal(signal.SIGINT)
        _, err = ex.communicate(timeout=10)
    finally:
        if ex.poll() is None:
            ex.kill()
    assert ex.returncode == 0, err
    for line in lines:
        # live step i: knee_flexion_r = 3 + 0.01 i + 0.5, knee_flexion_l = 12 + 0.01 i + 0.5
        assert line.startswith("box1 t=")
        t = float(line.split("t=")[1].split()[0])
        r = float(line.split(" R ")[1].split()[0])
        l = float(line.split(" L ")[1].split()[0])
        i = round(t / 0.01)
        assert abs(r - (3.5 + 0.01 * i)) < 1e-3 and abs(l - (12.5 + 0.01 * i)) < 1e-3, line


def test_query_state_example(endpoint, fake_box):
    box = fake_box("--listen", endpoint, "--count", "3", "--hold")
    box.expect("READY")
    box.done()
    r = subprocess.run([sys.executable, str(EXAMPLES / "query_state.py"), endpoint, "config"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    key, _, body = r.stdout.partition(" ")
    assert key == "kinestream/box1/state/config"
    assert json.loads(body)["config"] == {"box_id": "box1", "offset": 0.0}
