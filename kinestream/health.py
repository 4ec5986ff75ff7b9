"""Health snapshots: the ``kinestream-health/1`` document and helpers to fill it.

The pipeline builds one snapshot per second with :func:`health_snapshot` and hands it to
:meth:`kinestream.zenoh_io.BoxPublisher.publish_health`, which adds ``schema``, ``box``, ``utc``
and its own ``zenoh`` counters. Field meanings and an example are in ``docs/zenoh.md``.

Units: rates in Hz, latencies in milliseconds, times in seconds, memory in MB.
"""

from __future__ import annotations

import collections
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from kinestream.records import CalibrationState

SCHEMA_HEALTH = "kinestream-health/1"


@dataclass(frozen=True, slots=True)
class StageHealth:
    """One pipeline stage (drivers, fusion, smoother, writer, ...).

    Attributes:
        rate_hz: items leaving the stage per second, Hz.
        queue_depth: items waiting at the stage's input now.
        queue_capacity: bound of that queue (None when unbounded).
        latency_ms: median time an item spends in the stage, ms (None when not measured).
        dropped: items the stage discarded since start.
    """

    rate_hz: float
    queue_depth: int = 0
    queue_capacity: int | None = None
    latency_ms: float | None = None
    dropped: int = 0

    def to_dict(self) -> dict:
        return {
            "rate_hz": _num(self.rate_hz),
            "queue_depth": int(self.queue_depth),
            "queue_capacity": None if self.queue_capacity is None else int(self.queue_capacity),
            "latency_ms": _num(self.latency_ms),
            "dropped": int(self.dropped),
        }


def _num(x: float | None, nd: int = 3) -> float | None:
    if x is None:
        return None
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def imu_status(*, connected: bool, rate_hz: float, errors: int = 0, **extra: Any) -> dict:
    """The body of an ``imu/<segment>/status`` message.

    Args:
        connected: the port is open and samples arrive.
        rate_hz: samples per second over the last few seconds, Hz.
        errors: framing/checksum/read errors since start.
        extra: further fields passed through (e.g. ``port``, ``gaps``, ``last_sample_age_s``).
    """
    return {"connected": bool(connected), "rate_hz": _num(rate_hz), "errors": int(errors), **extra}


def health_snapshot(
    *,
    uptime_s: float,
    calibration: CalibrationState | str,
    stages: Mapping[str, StageHealth | Mapping[str, Any]],
    latency_ms: Mapping[str, float | None] | None = None,
    dropped: Mapping[str, int] | None = None,
    sensors: Mapping[str, Mapping[str, Any]] | None = None,
    process: ProcessMeter | None = None,
    **extra: Any,
) -> dict:
    """Assemble a health document body.

    Args:
        uptime_s: seconds since the pipeline started.
        calibration: current calibration state (``none``/``provisional``/``calibrated``).
        stages: per-stage figures, stage name -> :class:`StageHealth` (or its dict).
        latency_ms: end-to-end latencies in ms, e.g. ``{"live_p50": 12.0, "live_p95": 20.0,
            "refined_p50": 850.0}`` (sample arrival -> angles handed to the outputs).
        dropped: data dropped since start by cause, e.g. ``{"samples": 0, "invalid": 2}``.
        sensors: per segment, the same body as :func:`imu_status`.
        process: a :class:`ProcessMeter` kept by the caller; adds ``process`` (RSS MB, CPU %,
            threads).
        extra: further top-level fields passed through.
    """
    doc: dict[str, Any] = {
        "uptime_s": _num(uptime_s, 1),
        "calibration": CalibrationState(calibration).value,
        "stages": {k: (v.to_dict() if isinstance(v, StageHealth) else dict(v)) for k, v in stages.items()},
        "latency_ms": {k: _num(v) for k, v in (latency_ms or {}).items()},
        "dropped": {k: int(v) for k, v in (dropped or {}).items()},
    }
    if sensors is not None:
        doc["sensors"] = {k: dict(v) for k, v in sensors.items()}
    if process is not None:
        doc["process"] = process.stats()
    doc.update(extra)
    return doc


def health_problems(doc: Any) -> list[str]:
    """What is wrong with a published ``kinestream-health/1`` document (empty list = valid)."""
    if not isinstance(doc, dict):
        return ["payload is not a JSON object"]
    problems = []
    if doc.get("schema") != SCHEMA_HEALTH:
        problems.append(f"schema is {doc.get('schema')!r}, expected {SCHEMA_HEALTH!r}")
    for key, typ in (("box", str), ("utc", str), ("uptime_s", float | int), ("stages", dict),
                     ("latency_ms", dict), ("dropped", dict)):
        if not isinstance(doc.get(key), typ):
            problems.append(f"{key} is missing or has the wrong type")
    if doc.get("calibration") not in tuple(s.value for s in CalibrationState):
        problems.append(f"calibration {doc.get('calibration')!r} is not a calibration state")
    for name, st in (doc.get("stages") or {}).items():
        if not isinstance(st, dict) or not {"rate_hz", "queue_depth", "dropped"} <= set(st):
            problems.append(f"stages.{name} needs rate_hz, queue_depth and dropped")
    return problems


class ProcessMeter:
    """This process's resident memory (MB), CPU (% of one core since the previous call), threads."""

    def __init__(self) -> None:
        import psutil

        self._proc = psutil.Process(os.getpid())
        self._proc.cpu_percent(None)

    def stats(self) -> dict:
        with self._proc.oneshot():
            return {"rss_mb": round(self._proc.memory_info().rss / 1e6, 1),
                    "cpu_percent": self._proc.cpu_percent(None), "threads": self._proc.num_threads()}


class RateMeter:
    """Event rate over a sliding window (Hz), e.g. samples per second per IMU.

    Args:
        window_s: averaging window, s.
    """

    def __init__(self, window_s: float = 2.0):
        self.window_s = float(window_s)
        self._events: collections.deque[tuple[float, int]] = collections.deque()
        self.total = 0

    def tick(self, n: int = 1, now: float | None = None) -> None:
        """Count ``n`` events at monotonic time ``now`` (s; default: now)."""
        now = time.monotonic() if now is None else now
        self._events.append((now, n))
        self.total += n
        self._trim(now)

    def _trim(self, now: float) -> None:
        while self._events and self._events[0][0] < now - self.window_s:
            self._events.popleft()

    def rate_hz(self, now: float | None = None) -> float:
        """Events per second over the window ending at ``now`` (0 when there were none)."""
        now = time.monotonic() if now is None else now
        self._trim(now)
        return sum(n for _, n in self._events) / self.window_s


class LatencyWindow:
    """Percentiles of the most recent latencies.

    Args:
        size: how many recent values to keep.
    """

    def __init__(self, size: int = 1000):
        self._values: collections.deque[float] = collections.deque(maxlen=size)

    def add(self, latency_s: float) -> None:
        """Record one latency, seconds."""
        self._values.append(float(latency_s))

    def percentiles_ms(self, prefix: str = "") -> dict[str, float | None]:
        """``{prefix+"p50": ms, prefix+"p95": ms, prefix+"max": ms}`` (None when empty)."""
        if not self._values:
            return {f"{prefix}p50": None, f"{prefix}p95": None, f"{prefix}max": None}
        v = np.asarray(self._values) * 1e3
        return {f"{prefix}p50": _num(np.percentile(v, 50)), f"{prefix}p95": _num(np.percentile(v, 95)),
                f"{prefix}max": _num(v.max())}
