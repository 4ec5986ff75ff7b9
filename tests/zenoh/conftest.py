"""Fixtures for the Zenoh tests: per-test unix-socket endpoints and fake-box processes.

Isolation: every test gets its own socket directory (short, so the path stays below the 108-byte
unix socket limit even under pytest-xdist), multicast scouting is always off, and each session
opened here is closed in teardown (an open session with callbacks would hang interpreter exit).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest
from fake_box import FakeBox

from kinestream.zenoh_io import ZenohSettings, open_client, open_session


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
