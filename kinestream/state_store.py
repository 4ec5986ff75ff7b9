"""Persisted estimator state: one JSON document in the state folder, replaced atomically.

The streaming estimator's static state (IMU→joint vectors, axes, pelvis up, biases, calibration
state) is saved every few tens of seconds and at exit, so ``kinestream run`` resumes within seconds
after a crash or reboot instead of recalibrating. A write goes to a temporary file that is fsynced
and renamed over the old one: a power cut leaves either the old or the new document, never a mix.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from pathlib import Path

log = logging.getLogger(__name__)

STATE_FILE = "streaming_state.json"


class StateStore:
    """Load and save the streaming state document in ``folder``.

    Args:
        folder: the state folder (created on the first save).
    """

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        self.path = self.folder / STATE_FILE
        self.saves = 0

    def load(self) -> dict | None:
        """The saved document, or None when there is none or it cannot be read (logged)."""
        if not self.path.is_file():
            return None
        try:
            with open(self.path, encoding="utf-8") as f:
                doc = json.load(f)
        except (OSError, ValueError) as exc:
            log.warning("%s: cannot read the saved state (%s); starting without it", self.path, exc)
            return None
        if not isinstance(doc, dict):
            log.warning("%s: saved state is not a JSON object; starting without it", self.path)
            return None
        return doc

    def save(self, doc: dict) -> None:
        """Replace the saved document atomically (adds ``saved_utc``)."""
        if not doc:
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        body = dict(doc)
        body["saved_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        tmp = self.path.with_suffix(".json.tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(body, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        with contextlib.suppress(OSError):  # make the rename durable where the file system allows it
            fd = os.open(self.folder, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        self.saves += 1
