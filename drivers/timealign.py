"""Map every device clock to the output time base: the reference (pelvis) IMU clock.

Output time ``t_s`` (conventions.md "Time") is the pelvis device clock in seconds since the first
pelvis sample. Pelvis samples therefore get ``t_s = t_device_s - t0`` exactly; every other clock is
mapped through the host monotonic clock, which all ports share.

Model. A sample with device time τ on clock *k* was taken at host time ``H_k(τ) = τ + a_k + c_k τ``
(``c_k`` = drift of the device against the host, ``a_k`` offset). It is read by the host at
``h ≥ H_k(τ)``: the host arrival time of the record that completed it is an upper bound (USB/OS
latency and the ~8 ms read cadence only add delay). So ``H_k`` is the *lower envelope* of the
points ``(τ, h)``: per block of ``block_s`` device seconds the point with the smallest ``h - τ`` is
kept, and a line is fitted to the last ``window_s`` of block minima (least squares with rejection of
high residuals, i.e. blocks in which every read was late). Memory is bounded by the window.

``t_s = M(H_k(τ))`` where ``M`` maps host time to the reference clock (the inverse of the pelvis
fit). When a fit is refreshed the mapping would step by a few µs; a per-clock correction absorbs the
step and decays at ``max_slew`` (s per s), so mapped times never jump and stay monotonic.

Start-up. A clock's samples are buffered until its first block (and the reference's) is complete,
about ``block_s`` seconds, then released with the mapping known; no sample ever gets a NaN
``t_s``. A sample flagged ``CLOCK_JUMP`` (device reboot, counter reset) restarts that clock's fit
(its samples are buffered again for one block). If the reference clock itself jumps, ``M`` is
frozen at its last estimate and the reference device is fitted like any other clock, so the output
time line continues. For a hub, all sensors share one clock id and the reference hub clock maps by
identity (offset by the hub time of the first pelvis sample).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from kinestream.records import ImuSample, SampleFlag

log = logging.getLogger(__name__)

_JUMP = int(SampleFlag.CLOCK_JUMP)
_DUPLICATE = int(SampleFlag.DUPLICATE)


@dataclass(frozen=True)
class AlignParams:
    """Tuning of :class:`TimeAligner` (all times in seconds of device/host time)."""

    block_s: float = 1.0  #: device time per lower-envelope block
    window_s: float = 60.0  #: span of block minima used in a fit (bounded memory)
    min_blocks_for_drift: int = 5  #: below this the drift is taken as 0 (offset only)
    max_slew: float = 2e-4  #: decay rate of a mapping correction, s per s (200 ppm)
    reject_s: float = 3e-4  #: minimum residual above the line for a block to be rejected
    reference_timeout_s: float = 3.0  #: without any reference-segment sample after this much host time,
    #: the first clock seen becomes the reference (logged)


class ClockFit:
    """Lower-envelope fit of host arrival time against one device clock (see module docstring)."""

    def __init__(self, params: AlignParams) -> None:
        self.p = params
        self.reset()

    def reset(self) -> None:
        maxlen = max(2, int(math.ceil(self.p.window_s / self.p.block_s)))
        self.blocks: deque[tuple[float, float]] = deque(maxlen=maxlen)
        self._block_start: float | None = None
        self._best: tuple[float, float] | None = None  # (tau, h - tau) of the current block
        self.a = math.nan  # offset, s
        self.c = 0.0  # drift vs host, s/s
        self.refits = 0

    @property
    def ready(self) -> bool:
        return bool(self.blocks)

    def add(self, tau: float, host_s: float) -> bool:
        """Add one (device time, host arrival) point; True when the fit was refreshed."""
        o = host_s - tau
        if self._block_start is None:
            self._block_start = tau
        elif tau - self._block_start >= self.p.block_s:
            if self._best is not None:
                self.blocks.append(self._best)
            self._block_start = tau
            self._best = (tau, o)
            self._refit()
            return True
        if self._best is None or o < self._best[1]:
            self._best = (tau, o)
        return False

    def _refit(self) -> None:
        pts = np.asarray(self.blocks)
        tau, o = pts[:, 0], pts[:, 1]
        if len(pts) < self.p.min_blocks_for_drift:
            self.a, self.c = float(np.median(o)), 0.0
        else:
            keep = np.ones(len(pts), dtype=bool)
            for _ in range(2):
                t0 = tau[keep].mean()
                c, a0 = np.polyfit(tau[keep] - t0, o[keep], 1)
                resid = o - (a0 + c * (tau - t0))
                mad = np.median(np.abs(resid[keep] - np.median(resid[keep])))
                new_keep = resid <= max(4.0 * 1.4826 * mad, self.p.reject_s)
                if new_keep.sum() < self.p.min_blocks_for_drift or np.array_equal(new_keep, keep):
                    break
                keep = new_keep
            self.c = float(c)
            self.a = float(a0 - c * t0)
        self.refits += 1

    def host_of(self, tau: float) -> float:
        """Host time (s) at which device time ``tau`` (s) was sampled."""
        return tau + self.a + self.c * tau

    def device_of(self, host_s: float) -> float:
        """Inverse of :meth:`host_of`."""
        return (host_s - self.a) / (1.0 + self.c)

    def copy(self) -> ClockFit:
        other = ClockFit(self.p)
        other.a, other.c, other.refits = self.a, self.c, self.refits
        other.blocks = deque(self.blocks, maxlen=self.blocks.maxlen)
        return other


class _Clock:
    __slots__ = ("name", "fit", "pending", "corr", "last_tau", "last_t", "seg_last_t", "identity", "samples",
                 "jumps", "alpha", "beta", "mappable")

    def __init__(self, name: str, params: AlignParams) -> None:
        self.name = name
        self.fit = ClockFit(params)
        self.pending: list[ImuSample] = []
        self.corr = 0.0
        self.last_tau: float | None = None
        self.last_t = -math.inf  # output time of the last mapped sample (any segment)
        self.seg_last_t: dict[str, float] = {}  # per segment, to keep each segment monotonic
        self.identity = False  # True for the reference clock while it has not jumped
        self.samples = 0
        self.jumps = 0
        # Current mapping t_s = alpha + beta * t_device_s (before the continuity correction).
        self.alpha = math.nan
        self.beta = 1.0
        self.mappable = False


class TimeAligner:
    """Online alignment of samples from several device clocks onto the reference clock.

    Use :meth:`push` for every decoded sample with the host arrival time of the record that completed
    it and the id of the clock that stamped it (an Xbus port: its segment; a hub: one id for all its
    sensors). It returns the samples whose ``t_s`` is now known (possibly earlier ones of that clock
    released from the start-up buffer), each a copy with ``t_s`` set. :meth:`flush` releases what is
    still buffered at the end of a recording.

    Args:
        reference: segment whose clock is the output time base (default ``"pelvis"``).
        params: tuning, see :class:`AlignParams`.
    """

    def __init__(self, reference: str = "pelvis", params: AlignParams | None = None) -> None:
        self.reference = reference
        self.p = params or AlignParams()
        self._clocks: dict[str, _Clock] = {}
        self._ref_clock: _Clock | None = None
        self._ref_t0: float | None = None  # device time of the first reference sample on its clock
        self._M: ClockFit | None = None  # frozen host -> reference map after a reference jump
        self._first_host: float | None = None

    # ----------------------------------------------------------------------------------------
    def push(self, sample: ImuSample, host_ns: int, clock: str) -> list[ImuSample]:
        """Add one sample; return the samples (of any clock) whose output time is now known."""
        host_s = host_ns * 1e-9
        if self._first_host is None:
            self._first_host = host_s
        ck = self._clocks.get(clock)
        if ck is None:
            ck = self._clocks[clock] = _Clock(clock, self.p)
        ck.samples += 1
        if self._ref_clock is None:
            if sample.segment == self.reference:
                self._set_reference(ck, sample.t_device_s)
            elif host_s - self._first_host > self.p.reference_timeout_s:
                first = next(iter(self._clocks.values()))
                log.warning("no %r samples after %.1f s; using clock %r as the time reference",
                            self.reference, self.p.reference_timeout_s, first.name)
                self._set_reference(first, first.pending[0].t_device_s if first.pending else 0.0)
        if sample.flags and sample.flags & _JUMP:
            self._clock_jump(ck)
        changed = ck.fit.add(sample.t_device_s, host_s)
        out: list[ImuSample] = []
        if changed:
            self._after_refit(ck, out)
        if ck.mappable:
            if ck.pending:
                out.extend(self._map(ck, s) for s in ck.pending)
                ck.pending.clear()
            out.append(self._map(ck, sample))
        else:
            ck.pending.append(sample)
        return out

    def push_many(self, samples: list[ImuSample], host_ns: int, clock: str) -> list[ImuSample]:
        """Add the samples completed by one read (same host arrival, same clock); as :meth:`push`.

        Within one read the last sample has the smallest host-minus-device offset, so it alone can
        lower the envelope: the common case (aligned clock, no flags) costs one fit update per read.
        """
        ck = self._clocks.get(clock)
        if (
            ck is None or not ck.mappable or ck.pending or self._ref_clock is None or not samples
            or any(s.flags and s.flags & _JUMP for s in samples)
        ):
            out: list[ImuSample] = []
            for s in samples:
                out += self.push(s, host_ns, clock)
            return out
        ck.samples += len(samples)
        out = []
        if ck.fit.add(samples[-1].t_device_s, host_ns * 1e-9):
            self._after_refit(ck, out)
        m = self._map
        out += [m(ck, s) for s in samples]
        return out

    def flush(self) -> list[ImuSample]:
        """Release every buffered sample (end of stream), with the best mapping available.

        A clock whose fit never completed a block uses the minimum host-minus-device offset seen.
        """
        out: list[ImuSample] = []
        for ck in self._clocks.values():
            if not ck.pending:
                continue
            if not ck.fit.ready and not ck.identity:
                best = ck.fit._best
                if best is None:
                    continue
                ck.fit.a, ck.fit.c = best[1], 0.0
                ck.fit.blocks.append(best)
            self._force_reference()
            self._refresh()
            if ck.mappable:
                out.extend(self._map(ck, s) for s in ck.pending)
                ck.pending.clear()
        return out

    # ----------------------------------------------------------------------------------------
    def _force_reference(self) -> bool:
        if self._ref_clock is None and self._clocks:
            first = next(iter(self._clocks.values()))
            self._set_reference(first, first.pending[0].t_device_s if first.pending else 0.0)
        ref = self._ref_clock
        if ref is not None and not ref.fit.ready and ref.fit._best is not None:
            ref.fit.a, ref.fit.c = ref.fit._best[1], 0.0
            ref.fit.blocks.append(ref.fit._best)
        self._refresh()
        return self._ref_ready()

    def _set_reference(self, ck: _Clock, t0: float) -> None:
        self._ref_clock = ck
        self._ref_t0 = t0
        ck.identity = True
        log.debug("time reference: clock %r, t0 = %.6f s device time", ck.name, t0)
        self._refresh()

    def _clock_jump(self, ck: _Clock) -> None:
        ck.jumps += 1
        if ck is self._ref_clock and ck.identity:
            if ck.fit.ready:
                self._M = ck.fit.copy()
            ck.identity = False
        log.info("clock %r jumped: restarting its time fit", ck.name)
        ck.fit.reset()
        ck.last_tau = None
        ck.corr = 0.0  # a real outage: no continuity to keep
        self._refresh()

    def _ref_fit(self) -> ClockFit | None:
        if self._M is not None:
            return self._M
        return self._ref_clock.fit if self._ref_clock is not None else None

    def _ref_ready(self) -> bool:
        m = self._ref_fit()
        return m is not None and m.ready and self._ref_t0 is not None

    def _refresh(self) -> None:
        """Recompute every clock's linear map after a fit or the reference changed.

        ``t_s = M(H_k(tau)) - t0`` with ``H_k(tau) = tau (1 + c_k) + a_k`` and
        ``M(h) = (h - a_M) / (1 + c_M)``.
        """
        m = self._ref_fit()
        t0 = self._ref_t0
        ref_ok = m is not None and m.ready and t0 is not None
        for ck in self._clocks.values():
            if ck.identity:
                ck.mappable = t0 is not None
                ck.alpha, ck.beta = (0.0 - t0 if t0 is not None else math.nan), 1.0
            elif ck.fit.ready and ref_ok:
                ck.mappable = True
                ck.beta = (1.0 + ck.fit.c) / (1.0 + m.c)
                ck.alpha = (ck.fit.a - m.a) / (1.0 + m.c) - t0
            else:
                ck.mappable = False

    def _can_map(self, ck: _Clock) -> bool:
        return ck.mappable

    def _raw_map(self, ck: _Clock, tau: float) -> float:
        return ck.alpha + ck.beta * tau

    def _map(self, ck: _Clock, s: ImuSample) -> ImuSample:
        tau = s.t_device_s
        if ck.corr and ck.last_tau is not None:
            step = self.p.max_slew * max(tau - ck.last_tau, 0.0)
            ck.corr = 0.0 if abs(ck.corr) <= step else ck.corr - math.copysign(step, ck.corr)
        t = raw = ck.alpha + ck.beta * tau + ck.corr
        prev = ck.seg_last_t.get(s.segment, -math.inf)
        if s.flags and s.flags & _DUPLICATE:
            t = max(t, prev)
        elif t <= prev:
            t = math.nextafter(prev, math.inf)
        ck.last_tau = tau
        ck.last_t = raw
        ck.seg_last_t[s.segment] = t
        return ImuSample(s.segment, tau, t, s.acc_m_s2, s.gyr_rad_s, s.seq, s.flags)

    def _after_refit(self, ck: _Clock, out: list[ImuSample]) -> None:
        """A fit changed: keep mapped times continuous and release buffers that became mappable."""
        self._refresh()
        affected = [ck]
        if ck is self._ref_clock and self._M is None:
            affected = list(self._clocks.values())
        for other in affected:
            if other.identity or other.last_tau is None or other.pending:
                continue
            # Continuity at the last mapped sample: new mapping + corr must equal the old output.
            other.corr = other.last_t - self._raw_map(other, other.last_tau)
        for other in self._clocks.values():
            if other.pending and self._can_map(other):
                out.extend(self._map(other, s) for s in other.pending)
                other.pending.clear()

    @property
    def pending(self) -> int:
        """Samples held back because their clock is not aligned yet."""
        return sum(len(ck.pending) for ck in self._clocks.values())

    # ----------------------------------------------------------------------------------------
    def clock_info(self) -> dict[str, dict]:
        """Per clock: drift and offset against the reference clock, fit state.

        ``drift_ppm``: rate of the clock relative to the reference clock, ppm (positive = runs fast).
        ``offset_s``: output time of the clock's device time 0 (its first sample), s.
        """
        info = {}
        ref = self._ref_fit()
        for name, ck in self._clocks.items():
            d: dict = {"samples": ck.samples, "clock_jumps": ck.jumps, "refits": ck.fit.refits,
                       "reference": ck is self._ref_clock}
            if ck.identity:
                d["drift_ppm"] = 0.0
                d["offset_s"] = 0.0 - self._ref_t0 if self._ref_t0 is not None else math.nan
            elif ck.fit.ready and ref is not None and ref.ready and self._ref_t0 is not None:
                d["drift_ppm"] = ((1.0 + ref.c) / (1.0 + ck.fit.c) - 1.0) * 1e6
                d["offset_s"] = self._raw_map(ck, 0.0)
            else:
                d["drift_ppm"] = math.nan
                d["offset_s"] = math.nan
            d["drift_vs_host_ppm"] = ck.fit.c * 1e6 if ck.fit.ready else math.nan
            info[name] = d
        return info
