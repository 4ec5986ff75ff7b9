"""Fixtures for the Zenoh tests: per-test unix-socket endpoints and fake-box processes.

Isolation: every test gets its own socket directory (short, so the path stays below the 108-byte
unix socket limit even under pytest-xdist), multicast scouting is always off, and each session
opened here is closed in teardown (an open session with callbacks would hang interpreter exit).
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from kinestream.zenoh_io import ZenohSettings, open_client, open_session

FAKE_BOX = Path(__file__).with_name("fake_box.py")
ROOT = Path(__file__).resolve().parents[2]


class FakeBox:
    """A ``fake_box.py`` subprocess with line-based handshakes over stdin/stdout."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen(
            [sys.executable, str(FAKE_BOX), *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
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
                self.proc.wait(5)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait(5)


@pytest.fixture
def sock_dir():
    d = tempfile.mkdtemp(prefix="kz", dir="/tmp")
    yield Path(d)
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def endpoint(sock_dir) -> str:
    """A private unix-socket endpoint for this test."""
    return f"unixsock-stream/{sock_dir}/z.sock"


@pytest.fixture
def fake_box():
    """Start fake boxes: ``fake_box("--listen", ep, ...)``; all are stopped at teardown."""
    boxes: list[FakeBox] = []

    def start(*args: str) -> FakeBox:
        box = FakeBox(*args)
        boxes.append(box)
        return box

    yield start
    for box in boxes:
        box.stop()


@pytest.fixture
def sessions():
    """Open client (``sessions.client([ep])``) or hub (``sessions.hub(settings)``) sessions; all closed."""
    opened = []

    class _S:
        @staticmethod
        def client(connect: list[str]):
            s = open_client(connect)
            opened.append(s)
            return s

        @staticmethod
        def hub(settings: ZenohSettings):
            s = open_session(settings)
            opened.append(s)
            return s

    yield _S
    for s in opened:
        s.close()
