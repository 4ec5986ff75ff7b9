"""Donning, doffing and slip watch of the streaming estimator: when a re-calibration is due.

:class:`MountingWatch` runs on the grid steps at the re-identification buffer's rate
(``RecalibrationOptions.buffer_rate_hz``). It owns the donning detector, the hinge-residual slip
monitor, the re-identification buffer and the reference identification of the current mountings;
it runs the mounting checks on a background thread and decides (the method is described in the
module docstring of :mod:`kinestream.estimator.recalibration`). The estimator applies the decision:
:meth:`MountingWatch.push` returns a :class:`Recalibration` when the statics of some IMUs must be
replaced, and :attr:`MountingWatch.cols` are the angle columns to publish as not observable while a
check is under way or re-calibrated IMUs settle.
"""

from __future__ import annotations

import concurrent.futures
import copy
import logging
import math
from dataclasses import dataclass

import numpy as np

from kinestream.conventions import SEGMENTS, segment_columns
from kinestream.estimator import recalibration as recal
from kinestream.estimator.background import in_background
from kinestream.records import GridStep

log = logging.getLogger(__name__)

#: Per segment, the angle columns of the joints it belongs to.
COLUMNS_OF = {seg: segment_columns(seg) for seg in SEGMENTS}


@dataclass(frozen=True)
class Recalibration:
    """A re-calibration that became due: replace the statics of the IMUs in ``changed`` by those of
    the re-identification ``idf``. ``reason``: ``"donning"`` or ``"slip"``; ``cmp``: the comparison
    with the reference that decided it."""

    idf: recal.Identified
    changed: frozenset[str]
    reason: str
    cmp: recal.MountingComparison


def describe(cmp: recal.MountingComparison, segs) -> str:
    """Frame turn (deg) and joint-centre shift (cm) of each IMU of ``segs``, for the log."""
    return ", ".join(f"{s} {cmp.angle_deg[s]:.1f} deg/{100 * cmp.shift_m[s]:.1f} cm"
                     for s in SEGMENTS if s in segs)


class MountingWatch:
    """Donning / doffing / slip state of one stream (times in s on the output time base).

    Args:
        opts: :class:`~kinestream.estimator.recalibration.RecalibrationOptions`.

    :meth:`start` is called once the grid rate is known (at the end of the warm-up); before it the
    watch takes no steps and :meth:`health` reports zeros.
    """

    def __init__(self, opts: recal.RecalibrationOptions) -> None:
        self.opts = opts
        self.donning = recal.DonningDetector(opts)
        self.monitor = recal.SlipMonitor(opts)
        self.buffer: recal.StepBuffer | None = None
        self.reference: recal.Identified | None = None  #: identification of the current mountings
        self.pending: str | None = None  #: None, "donning" or "slip"
        self.suspects: frozenset[str] = frozenset()
        self.every = 1  #: grid steps per watched step
        self.cols = np.zeros(18, dtype=bool)  #: angle columns flagged not observable
        self.mounting_checks = 0
        self.check_cpu_s = 0.0
        self._absent: frozenset[str] = frozenset()
        self._attempts = 0
        self._buffer_from = -math.inf  # grid time from which steps enter the re-identification buffer
        self._last_check_t = -math.inf
        self._check: tuple[float, concurrent.futures.Future] | None = None  # (data time taken, result)
        self._settle: dict[str, float] = {}  # segment -> time its joints are observable again

    def start(self, rate_hz: float, t_s: float, absent: frozenset[str],
              reference: recal.Identified | None) -> None:
        """Begin watching at grid rate ``rate_hz`` from time ``t_s``; ``absent``: IMUs without data
        from the start; ``reference``: the warm-up's identification, or None (the first check then
        identifies the reference)."""
        ro = self.opts
        self.every = max(1, int(round(rate_hz / ro.buffer_rate_hz)))
        self.buffer = recal.StepBuffer(ro.buffer_s, ro.buffer_rate_hz, rate_hz / self.every,
                                       ro.motion_rate_rad_s)
        self._absent = absent
        self.reference = reference
        self._last_check_t = t_s

    def set_axes(self, axes: dict[str, np.ndarray], excluded: frozenset[str]) -> None:
        """Hinge axes of the slip monitor (the current statics'), without the IMUs in ``excluded``."""
        self.monitor.set_axes(axes, excluded)

    def recalibrated(self, t_s: float, rc: Recalibration) -> None:
        """The estimator applied ``rc`` at ``t_s``: its identification is the new reference, and the
        re-calibrated IMUs' joints stay flagged for ``settle_s``."""
        self.reference = rc.idf
        for seg in rc.changed:
            self._settle[seg] = t_s + self.opts.settle_s
        self._set_flags(t_s)

    def health(self) -> dict:
        """Health view (JSON-safe): donning and slip counters and the check under way."""
        return {"donnings": self.donning.donnings, "doffings": self.donning.doffings,
                "sensors_off": self.donning.off, "mounting_checks": self.mounting_checks,
                "check_cpu_s": round(self.check_cpu_s, 3), "pending": self.pending,
                "suspects": sorted(self.suspects), "monitor_trips": self.monitor.trips,
                "last_trip": None if self.monitor.last_trip is None else self.monitor.last_trip.summary()}

    def push(self, step: GridStep) -> Recalibration | None:
        """Take every :attr:`every`-th grid step (the re-identification buffer's rate, ``buffer_rate_hz``):
        donning detector, slip monitor, re-identification buffer and the mounting checks. Returns the
        re-calibration that became due, if any."""
        ro = self.opts
        w = step.gyr - step.gyr_bias
        present = np.array([seg not in step.missing for seg in SEGMENTS])
        w = np.where(np.isfinite(w), w, 0.0)
        rates = np.linalg.norm(w, axis=1)
        ev = self.donning.push(step.t_s, rates, step.acc, present)
        if ev == "doffed":
            log.warning("all IMUs at rest for %.0f s (at %.1f s): sensors off the body?", ro.doff_min_s,
                        step.t_s)
            self._set_flags(step.t_s)
        if ev is not None:
            self._check = None  # a check of the buffer before the sensors came off means nothing now
            self.monitor.reset()
        if ev == "donned":
            log.warning("movement again at %.1f s after the sensors were at rest: new donning; the "
                        "mountings are checked on the next %.0f s of movement", step.t_s, ro.buffer_s)
            self.pending, self.suspects, self._attempts = "donning", frozenset(SEGMENTS), 0
            self.buffer.clear()
            self._buffer_from = step.t_s + ro.don_skip_s
            self._set_flags(step.t_s)
        if ro.monitor and self.pending is None and not self.donning.off and self.reference is not None:
            trip = self.monitor.push(step.t_s, w, present)
            if trip is not None:
                self._on_trip(step, trip)
        buf = self.buffer
        if step.t_s < self._buffer_from:
            return None
        buf.push(step.t_s, np.where(np.isfinite(step.acc), step.acc, 0.0), w, step.R_fused, ~present,
                 step.gyr_bias)
        if self._settle and min(self._settle.values()) <= step.t_s:
            self._set_flags(step.t_s)
        if self._check is not None:
            t_taken, result = self._check
            if step.t_s - t_taken < ro.check_delay_s:
                return None
            self._check = None
            return self._check_mounting(step, result)
        if self.donning.off or not buf.full or buf.moving_fraction() < ro.min_moving_fraction:
            return None
        due = (self.pending is not None or self.reference is None
               or (ro.slip_check_s > 0 and step.t_s - self._last_check_t >= ro.slip_check_s))
        if due:
            self._last_check_t = step.t_s
            self.mounting_checks += 1
            snapshot = copy.deepcopy(buf)  # the buffer keeps filling while the thread works
            job = in_background(recal.identify, snapshot, self._absent, name="mounting-check")
            self._check = (step.t_s, job)
        return None

    def _on_trip(self, step: GridStep, trip: recal.MonitorTrip) -> None:
        """The hinge-residual monitor tripped: the suspected IMUs' joints are flagged at once and a
        slip check starts on a buffer from now (a check of a buffer from before is dropped: it would
        mix the two mountings)."""
        ro = self.opts
        log.warning("%s: rates no longer fit the hinge axes at %.1f s (residual ratio %s, baseline %s); "
                    "joints flagged not observable, mounting check on the next %.0f s of movement",
                    ", ".join(s for s in SEGMENTS if s in trip.segments), step.t_s,
                    {j: round(v, 2) for j, v in trip.short.items()},
                    {j: round(v, 2) for j, v in trip.baseline.items()}, ro.buffer_s)
        self.pending, self.suspects, self._attempts = "slip", trip.segments, 0
        self._check = None
        self.buffer.clear()
        self._set_flags(step.t_s)

    def _set_flags(self, t_s: float) -> None:
        """Columns flagged not observable: all while the sensors are off or a donning is being checked,
        the joints of suspected IMUs while a slip is confirmed, of re-calibrated IMUs while they settle."""
        self._settle = {seg: t for seg, t in self._settle.items() if t > t_s}
        cols = np.zeros(18, dtype=bool)
        segs = set(self._settle)
        if self.donning.off:
            segs = set(SEGMENTS)
        if self.pending is not None:
            segs |= set(self.suspects)
        for seg in segs:
            cols[COLUMNS_OF[seg]] = True
        self.cols = cols

    def _check_mounting(self, step: GridStep, result: concurrent.futures.Future) -> Recalibration | None:
        """Compare a buffer's re-identification (``result``, from the background thread) with the
        reference identification (module docstring of estimator/recalibration.py); a suspected slip
        is confirmed on a fresh buffer first."""
        ro = self.opts
        try:
            idf = result.result()
        except (ValueError, np.linalg.LinAlgError, RuntimeError) as exc:
            log.warning("mounting check at %.1f s failed (%s); retried on the next buffer", step.t_s, exc)
            self.buffer.clear()
            return None
        self.check_cpu_s += idf.cpu_s
        if self.reference is None:
            self.reference = idf
            log.info("mounting reference identified at %.1f s (%.2f s CPU)", step.t_s, idf.cpu_s)
            return None
        ref = self.reference
        segs = [s for s in SEGMENTS if s not in ref.absent]
        cmp = recal.compare_mountings(ref.vectors, ref.axes, ref.pelvis_up, idf, ro, segs, ref.quality)
        log.debug("mounting check at %.1f s (%s, %.2f s CPU): angles %s, inconclusive %s", step.t_s,
                  self.pending or "periodic", idf.cpu_s, {s: round(a, 1) for s, a in cmp.angle_deg.items()},
                  sorted(cmp.inconclusive))
        pending = self.pending
        if pending is None:
            suspects = cmp.beyond(ro, ro.recheck_fraction)
            if suspects:
                log.warning("%s: mounting may have changed (%s); confirming on the next %.0f s of movement",
                            ", ".join(sorted(suspects)), describe(cmp, suspects), ro.buffer_s)
                self.pending, self.suspects, self._attempts = "slip", suspects, 0
                self.buffer.clear()
                self._set_flags(step.t_s)
            elif (not cmp.inconclusive and not cmp.beyond(ro, ro.reference_fraction)
                  and recal.quality_score(idf.quality) < recal.quality_score(ref.quality)):
                self.reference = idf  # a cleaner identification of the same mountings
            return None
        self._attempts += 1
        if pending == "slip":
            changed = cmp.changed
            unsure = self.suspects & cmp.inconclusive
        else:  # a donning: every IMU may have moved
            changed = cmp.changed
            unsure = cmp.inconclusive
        if unsure and self._attempts < ro.max_attempts:
            log.info("%s check at %.1f s inconclusive for %s (movement the model does not fit); retrying",
                     pending, step.t_s, ", ".join(sorted(unsure)))
            self.buffer.clear()
            return None
        self.pending, self.suspects = None, frozenset()
        # the residual level is learnt again: from the new statics, or as the normal level of
        # mountings the check found unchanged (so one such level does not trip again and again)
        self.monitor.reset()
        if pending == "donning" and changed:
            # a donning re-straps the whole body: an IMU the checks could not decide on is taken as moved
            changed = changed | cmp.inconclusive
        if not changed and unsure:
            log.warning("%s check at %.1f s still inconclusive for %s after %d buffers; statics kept",
                        pending, step.t_s, ", ".join(sorted(unsure)), self._attempts)
            self._set_flags(step.t_s)
            return None
        if not changed:
            log.info("%s check at %.1f s: mountings unchanged", pending, step.t_s)
            if not cmp.inconclusive:
                # its buffer lies wholly after the suspicion: the reference from now on, so that a
                # turn below the thresholds (left uncorrected) is not suspected again at every check
                self.reference = idf
            self._set_flags(step.t_s)
            return None
        return Recalibration(idf, changed, pending, cmp)

