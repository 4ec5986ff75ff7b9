"""The streaming pipeline: source → grid → fusion → fixed-lag smoother → listeners, one thread.

A source is any iterator of :class:`~kinestream.records.ImuSample` (a live
:class:`~kinestream.live_source.LiveSource`, a recording from
:func:`~kinestream.sources.open_recording`, optionally wrapped in :func:`~kinestream.pacing.paced`
for real-time replay). Data flow one way through typed records: ``ImuSample`` →
:class:`~kinestream.grid.RawStep` → :class:`~kinestream.records.GridStep` →
:class:`~kinestream.records.JointAngles` → every :class:`~kinestream.listeners.Listener`.

Per stage (``drivers`` = reading/decoding/aligning and the grid, ``fusion`` = orientation filters,
``smoother``, ``output`` = listeners) the processing (CPU) time is accumulated, so the real-time factor
(processing time / data time) of each stage is known; the live and refined latencies (sample
arrival → angles handed to the listeners, monotonic clock) are kept in sliding windows. A health
snapshot goes to the listeners every ``health_every_s`` (wall time), and the estimator's static
state is persisted through a :class:`~kinestream.state_store.StateStore` every ``persist_every_s``
of data time and at the end.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from kinestream.estimator.streaming import StreamingEstimator
from kinestream.grid import FusionStage, GridAssembler
from kinestream.health import LatencyWindow, ProcessMeter, RateMeter, StageHealth, health_snapshot
from kinestream.listeners import Listener
from kinestream.records import CalibrationState, GridStep, ImuSample
from kinestream.systemd import Watchdog, sd_notify

log = logging.getLogger(__name__)

STAGES = ("drivers", "fusion", "smoother", "output")


@dataclass
class PipelineStats:
    """Totals of one run.

    Attributes:
        samples: IMU samples read. steps: grid steps. live / refined: angle records emitted.
        data_s: output time covered, s. wall_s: wall time of the run, s.
        stage_s: processing time per stage, s: CPU time of the pipeline thread (GTSAM is built
            without threads here), so other processes sharing the core do not inflate it.
        cpu_s: CPU time of the whole process (all threads, e.g. the Zenoh worker), s.
        latency_ms: live/refined latency percentiles, ms.
        stopped: the run ended on a stop request (Ctrl-C / SIGTERM) rather than end of data.
        calibration: final calibration state.
    """

    samples: int = 0
    steps: int = 0
    live: int = 0
    refined: int = 0
    data_s: float = 0.0
    wall_s: float = 0.0
    cpu_s: float = 0.0
    stage_s: dict[str, float] = field(default_factory=lambda: dict.fromkeys(STAGES, 0.0))
    latency_ms: dict[str, float | None] = field(default_factory=dict)
    stopped: bool = False
    calibration: str = CalibrationState.NONE.value

    def rtf(self, stage: str | None = None) -> float:
        """Real-time factor of one stage (or the sum of all), processing s per data s."""
        if self.data_s <= 0:
            return math.nan
        total = self.stage_s[stage] if stage else sum(self.stage_s.values())
        return total / self.data_s


class Pipeline:
    """Run a source through the estimator into the listeners.

    Args:
        source: iterator of :class:`ImuSample` (with optional ``stats`` and ``close()``).
        estimator: the :class:`StreamingEstimator` (configured with calibration / resumed state).
        listeners: outputs.
        state_store: where the static state is persisted (None: not persisted).
        persist_every_s: persistence period in data time, s.
        health_every_s: health period in wall time, s.
        stop: an event that ends the run cleanly when set (signal handlers set it).
    """

    def __init__(self, source: Iterable[ImuSample], estimator: StreamingEstimator,
                 listeners: Sequence[Listener] = (), *, state_store=None, persist_every_s: float = 30.0,
                 health_every_s: float = 1.0, stop: threading.Event | None = None) -> None:
        self.source = source
        self.estimator = estimator
        self.listeners = list(listeners)
        self.state_store = state_store
        self.persist_every_s = float(persist_every_s)
        self.health_every_s = float(health_every_s)
        self.stop = stop if stop is not None else threading.Event()
        self.grid = GridAssembler()
        self.fusion = FusionStage()
        self.stats = PipelineStats()
        self.live_latency = LatencyWindow(2000)
        self.refined_latency = LatencyWindow(2000)
        self._rates = {s: RateMeter() for s in STAGES}
        self._t0_data = math.nan
        self._last_persist_t = math.nan
        self._last_calibration = None
        self._ready_sent = False
        self._watchdog = Watchdog()
        self._process = None
        self._start_mono = time.monotonic()
        self.last_health: dict | None = None
        self._arrivals: collections.deque[tuple[float, float]] = collections.deque(maxlen=200_000)
        # IMUs silent now (the grid holds their last values; the estimator publishes NaN for their
        # joints, never the stale estimate): segment -> output time the silence began, s
        self._stale_since: dict[str, float] = {}
        self._last_step_t = math.nan

    # ----------------------------------------------------------------------------- run
    def run(self) -> PipelineStats:
        """Process until the source ends or :attr:`stop` is set; flush everything; return stats."""
        st = self.stats
        pc = time.thread_time
        wall0 = time.perf_counter()
        cpu0 = time.process_time()
        self._start_mono = time.monotonic()
        next_health = time.monotonic() + self.health_every_s
        try:
            self._process = ProcessMeter()
        except Exception:  # psutil missing or unsupported: health simply lacks the process block
            self._process = None
        it = iter(self.source)
        try:
            while not self.stop.is_set():
                t_a = pc()
                try:
                    s = next(it)
                except StopIteration:
                    break
                arrival = time.monotonic()
                st.samples += 1
                raw = self.grid.push(s, arrival)
                t_b = pc()
                st.stage_s["drivers"] += t_b - t_a
                if raw:
                    self._process_steps(raw)
                now = time.monotonic()
                if now >= next_health:
                    next_health = now + self.health_every_s
                    self._health()
            st.stopped = self.stop.is_set()
            t0 = pc()
            out = self.estimator.finish()
            st.stage_s["smoother"] += pc() - t0
            self._dispatch(out, time.monotonic())
        finally:
            self._persist(force=True)
            self._health()
            for lst in self.listeners:
                try:
                    lst.close()
                except Exception as exc:  # one broken output must not lose the others' data
                    log.error("closing %s failed: %s", type(lst).__name__, exc)
            close = getattr(self.source, "close", None)
            if close is not None:
                close()
            st.wall_s = time.perf_counter() - wall0
            st.cpu_s = time.process_time() - cpu0
            st.latency_ms = {**self.live_latency.percentiles_ms("live_"),
                             **self.refined_latency.percentiles_ms("refined_")}
            st.calibration = self.estimator.state.value
        return st

    def _process_steps(self, raw) -> None:
        st = self.stats
        pc = time.thread_time
        for r in raw:
            t0 = pc()
            fused = self.fusion.update(r)
            t1 = pc()
            st.stage_s["fusion"] += t1 - t0
            self._note_stale(r.t_s, r.stale)  # also before fusion is up (an IMU missing from the start)
            if fused is None:
                continue
            st.steps += 1
            self._arrivals.append((r.t_s, r.arrival_s))
            if self._t0_data != self._t0_data:
                self._t0_data = r.t_s
            st.data_s = r.t_s - self._t0_data
            out = self.estimator.push(GridStep(r.t_s, r.acc, r.gyr, fused[0], fused[1], r.arrival_s,
                                               fused[2]))
            t2 = pc()
            st.stage_s["smoother"] += t2 - t1
            self._rates["smoother"].tick()
            if out:
                self._dispatch(out, time.monotonic(), r.arrival_s)
                st.stage_s["output"] += pc() - t2
            if self.persist_every_s > 0 and (self._last_persist_t != self._last_persist_t
                                             or r.t_s - self._last_persist_t >= self.persist_every_s):
                if self.estimator.statics is not None:
                    self._persist()
                    self._last_persist_t = r.t_s
        self._watchdog.kick()

    def _dispatch(self, out, now: float, arrival: float | None = None) -> None:
        st = self.stats
        for a in out:
            if a.stage == "live":
                st.live += 1
                if arrival is not None:
                    self.live_latency.add(now - arrival)
            else:
                st.refined += 1
                age = self._refined_age(a, now)
                if age == age:
                    self.refined_latency.add(age)
            for lst in self.listeners:
                lst.on_angles(a)
        if out and not self._ready_sent:
            self._ready_sent = True
            sd_notify("READY=1")
        cal = self.estimator.state
        if cal != self._last_calibration and self.estimator.statics is not None:
            self._last_calibration = cal
            doc = self.estimator.statics_doc()
            for lst in self.listeners:
                lst.on_calibration(doc)

    def _note_stale(self, t_s: float, stale: tuple[str, ...]) -> None:
        self._last_step_t = t_s
        for seg in stale:
            if seg not in self._stale_since:
                self._stale_since[seg] = t_s
                log.warning("%s: no samples since %.2f s; joints that depend on it are NaN", seg, t_s)
        for seg in [s for s in self._stale_since if s not in stale]:
            log.warning("%s: samples again at %.2f s (out for %.2f s)", seg, t_s,
                        t_s - self._stale_since[seg])
            del self._stale_since[seg]

    def _refined_age(self, a, now: float) -> float:
        """Refined latency: how long after its own step arrived the refined record is handed out, s."""
        q = self._arrivals
        arr = math.nan
        while q and q[0][0] <= a.t_s:
            t, arr = q.popleft()
        return now - arr

    # ----------------------------------------------------------------------------- health, state
    def health(self) -> dict:
        """The current health snapshot body (see :func:`kinestream.health.health_snapshot`)."""
        st = self.stats
        est = self.estimator
        stages = {
            "drivers": StageHealth(rate_hz=self._sample_rate(), queue_depth=self.grid.queue_depth),
            "fusion": StageHealth(rate_hz=self._rates["smoother"].rate_hz(), queue_depth=0),
            "smoother": StageHealth(rate_hz=self._rates["smoother"].rate_hz(),
                                    queue_depth=est.buffered_steps),
            "output": StageHealth(rate_hz=self._rates["smoother"].rate_hz(), queue_depth=0),
        }
        sensors = None
        src_stats = getattr(self.source, "stats", None)
        if isinstance(src_stats, dict) and src_stats:
            sensors = {seg: self._sensor_health(seg, d) for seg, d in src_stats.items()}
        return health_snapshot(
            uptime_s=time.monotonic() - self._start_mono, calibration=est.state, stages=stages,
            latency_ms={**self.live_latency.percentiles_ms("live_"),
                        **self.refined_latency.percentiles_ms("refined_")},
            dropped={"samples": self.grid.skipped, "stale_steps": self.grid.stale_steps},
            sensors=sensors, process=self._process,
            rtf={s: (round(st.stage_s[s] / st.data_s, 4) if st.data_s > 0 else None) for s in STAGES},
            smoother={"window_keyframes": est.window_keyframes, "updates": est.updates,
                      "restarts": est.restarts, "failures": est.failures,
                      "recalibration": est.recalibration_health(),
                      "hip_rotation": {**est.drift.summary(), "factors": est.drift_factors},
                      "model_fit": est.model_fit},
            data_time_s=round(st.data_s, 3), outputs=self._output_health())

    def _output_health(self) -> dict:
        """Per output with a write-error count (angle CSV): failed writes and the last error."""
        out = {}
        for lst in self.listeners:
            n = getattr(lst, "write_errors", None)
            if n is not None:
                name = str(getattr(lst, "path", type(lst).__name__))
                out[name] = {"write_errors": int(n), "last_error": getattr(lst, "last_write_error", None)}
        return out

    def _sensor_health(self, seg: str, d: dict) -> dict:
        """One segment's health: connected (port open and samples arriving), errors (link errors
        since start: dropped bytes, bad checksums, lost samples, clock jumps), a message when not ok."""
        errors = sum(int(d.get(k, 0) or 0) for k in ("dropped_bytes", "bad_checksums", "counter_gaps",
                                                       "clock_jumps", "invalid"))
        out = {"connected": bool(d.get("connected", True)) and seg not in self._stale_since,
               "rate_hz": d.get("rate_hz"), "errors": errors}
        if seg in self._stale_since:
            gone = self._last_step_t - self._stale_since[seg]
            out["message"] = (f"{seg}: no samples for {gone:.1f} s"
                              + (f" ({d['last_error']})" if d.get("last_error") else "")
                              + "; joints that depend on it are NaN")
        elif not out["connected"]:
            out["message"] = f"{seg}: port not connected ({d.get('last_error') or 'no samples yet'})"
        return out

    def _sample_rate(self) -> float:
        return self.stats.samples / self.stats.data_s if self.stats.data_s > 0 else 0.0

    def _health(self) -> None:
        doc = self.health()
        self.last_health = doc
        for lst in self.listeners:
            lst.on_health(doc)

    def _persist(self, force: bool = False) -> None:
        if self.state_store is None or self.estimator.statics is None:
            return
        try:
            self.state_store.save(self.estimator.statics_doc())
        except OSError as exc:
            log.error("cannot persist the estimator state to %s: %s", self.state_store.path, exc)
