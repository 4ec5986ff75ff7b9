"""Outputs of the pipeline: listeners on the angle stream (python-can's Notifier/Listener idea).

Every listener gets every :class:`~kinestream.records.JointAngles` (``stage`` live or refined), each
health snapshot (once per second) and calibration changes; each decides what to keep.

* :class:`CsvListener` — the refined stream to an angle CSV (conventions.md columns, then the
  calibration state, per-angle marginal std in degrees and observability flags), crash-safe.
* :class:`ZenohListener` — both stages, health and calibration through a
  :class:`~kinestream.zenoh_io.BoxPublisher` (never blocks).
* :class:`CallbackListener` — a user function (tests, benchmarks).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Mapping
from typing import Any

from kinestream.angles_file import AngleCsvWriter
from kinestream.conventions import ANGLE_COLUMNS
from kinestream.records import JointAngles

log = logging.getLogger(__name__)

#: Extra columns of the angle CSV written by :class:`CsvListener`, after the 18 angles.
QUALITY_COLUMNS: tuple[str, ...] = (("calibration",) + tuple(f"std_{c}" for c in ANGLE_COLUMNS)
                                    + tuple(f"obs_{c}" for c in ANGLE_COLUMNS))


class Listener:
    """Base class: override what you need; all methods are called from the pipeline thread."""

    def on_angles(self, a: JointAngles) -> None:
        """One step's angles (live or refined)."""

    def on_health(self, snapshot: Mapping[str, Any]) -> None:
        """A health snapshot body (:func:`kinestream.health.health_snapshot`)."""

    def on_calibration(self, doc: Mapping[str, Any]) -> None:
        """The static state changed (calibration state, vectors, axes)."""

    def close(self) -> None:
        """Flush and release (called once at the end, also after Ctrl-C / SIGTERM)."""


class CsvListener(Listener):
    """Refined angles to an append-only CSV (flushed and fsynced at least every ``flush_s``).

    Args:
        path: output ``.csv``; an existing file with another header is never overwritten.
        stage: which stage to write (``"refined"``, or ``"live"`` for debugging).
        flush_s: flush period, s.
    """

    def __init__(self, path: str | os.PathLike, stage: str = "refined", flush_s: float = 1.0) -> None:
        self.stage = stage
        self.writer = AngleCsvWriter(path, extra_columns=QUALITY_COLUMNS, flush_s=flush_s)
        self.path = self.writer.path
        self._last_t = -float("inf")
        self.write_errors = 0  #: failed writes (disk full, I/O error); the pipeline goes on
        self.last_write_error: str | None = None
        self._failing = False

    @property
    def rows(self) -> int:
        return self.writer.rows

    def on_angles(self, a: JointAngles) -> None:
        if a.stage != self.stage or not a.t_s > self._last_t:
            return
        self._last_t = a.t_s
        extras = ([a.calibration.value] + [float(x) for x in a.std_deg]
                  + [1.0 if o else 0.0 for o in a.observable])
        try:
            self.writer.write(a.t_s, a.angles_deg, extras)
        except OSError as exc:
            self.write_errors += 1
            self.last_write_error = exc.strerror or str(exc)
            if not self._failing:
                self._failing = True
                log.error("%s: cannot write angles (%s); rows are lost until it works again", self.path,
                          self.last_write_error)
            return
        if self._failing:
            self._failing = False
            log.warning("%s: writing angles again after %d failed writes", self.path, self.write_errors)

    def close(self) -> None:
        try:
            self.writer.close()
        except OSError as exc:
            self.write_errors += 1
            self.last_write_error = exc.strerror or str(exc)
            log.error("%s: closing failed (%s); the last rows may be lost", self.path, self.last_write_error)


class ZenohListener(Listener):
    """Publish through an open :class:`~kinestream.zenoh_io.BoxPublisher` (closed by :meth:`close`)."""

    def __init__(self, publisher) -> None:
        self.publisher = publisher

    def on_angles(self, a: JointAngles) -> None:
        self.publisher.publish_angles(a)

    def on_health(self, snapshot: Mapping[str, Any]) -> None:
        self.publisher.publish_health(snapshot)
        for seg, status in (snapshot.get("sensors") or {}).items():
            self.publisher.publish_imu_status(seg, status)

    def on_calibration(self, doc: Mapping[str, Any]) -> None:
        self.publisher.set_calibration(doc)

    def close(self) -> None:
        self.publisher.close()


class CallbackListener(Listener):
    """Calls ``fn(angles)`` for every angle record (and ``health_fn(snapshot)`` if given)."""

    def __init__(self, fn: Callable[[JointAngles], None],
                 health_fn: Callable[[Mapping[str, Any]], None] | None = None) -> None:
        self.fn = fn
        self.health_fn = health_fn

    def on_angles(self, a: JointAngles) -> None:
        self.fn(a)

    def on_health(self, snapshot: Mapping[str, Any]) -> None:
        if self.health_fn is not None:
            self.health_fn(snapshot)
