"""From the merged sample stream to the common grid: all seven IMUs at every pelvis sample time.

:class:`GridAssembler` holds each pelvis sample until every other IMU has a sample at or after its
time, then interpolates the other IMUs linearly to it (the same rule as the offline solve's
``common_grid``). An IMU that has sent nothing for ``max_wait_s`` of grid time does not hold the
grid back: its last values are held and the step is marked in ``stale``; a silent pelvis hands the
grid clock to another IMU. :class:`FusionStage` runs
one streaming orientation filter per IMU on the grid (as the offline solve fuses the resampled data).
Units: s, m/s², rad/s; orientations IMU→nav.
"""

from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass

import numpy as np

from kinestream.conventions import SEGMENTS
from kinestream.fusion import FusionParams, OrientationFilter
from kinestream.fusion.ekf import quat_to_matrix
from kinestream.records import ImuSample, SampleFlag

log = logging.getLogger(__name__)

_SKIP = int(SampleFlag.INVALID | SampleFlag.DUPLICATE)
_IDX = {s: i for i, s in enumerate(SEGMENTS)}


@dataclass
class RawStep:
    """One grid step before fusion: time (s), (7, 3) specific force and rate, arrival (monotonic s)."""

    t_s: float
    acc: np.ndarray
    gyr: np.ndarray
    arrival_s: float
    stale: tuple[str, ...] = ()


class GridAssembler:
    """Resample the merged stream onto the sample times of a reference IMU (the pelvis).

    Each reference sample is held until every other IMU has a sample at or after its time, then the
    others are interpolated linearly to it. An IMU that has sent nothing for ``max_wait_s`` (grid
    time) does not hold the grid back: its last values are held and the step names it in ``stale``.
    When the pelvis itself falls silent for ``max_wait_s``, the first live IMU in
    :data:`~kinestream.conventions.SEGMENTS` order becomes the reference (the pelvis is then
    ``stale``) until the pelvis sends again; the grid times stay increasing across a switch.

    Args:
        max_wait_s: how far (grid time) the grid may run ahead of a silent IMU before that IMU's
            last values are held, s.
    """

    def __init__(self, max_wait_s: float = 0.25) -> None:
        self.max_wait_s = float(max_wait_s)
        self._hist: list[collections.deque] = [collections.deque() for _ in SEGMENTS]  # (t, acc, gyr)
        self._pending: collections.deque[tuple[float, float]] = collections.deque()  # (t, arrival)
        self._ref = 0
        self._last_t = -math.inf  # newest grid time handed out or queued, s
        self._first_t = math.nan  # first sample time of a non-reference IMU, s
        self.skipped = 0
        self.stale_steps = 0
        self.steps = 0
        self.reference_switches = 0

    @property
    def queue_depth(self) -> int:
        """Reference samples waiting for the other IMUs."""
        return len(self._pending)

    @property
    def reference(self) -> str:
        """The segment whose sample times are the grid."""
        return SEGMENTS[self._ref]

    def push(self, s: ImuSample, arrival_s: float) -> list[RawStep]:
        """Add one sample; returns the grid steps that became complete."""
        i = _IDX.get(s.segment)
        t = s.t_s
        if i is None or not (t == t) or (int(s.flags) & _SKIP):
            self.skipped += 1
            return []
        h = self._hist[i]
        if h and t <= h[-1][0]:
            self.skipped += 1
            return []
        h.append((t, s.acc_m_s2, s.gyr_rad_s))
        if i != self._ref:
            self._choose_reference(i, t)
        if i == self._ref and t > self._last_t:
            self._pending.append((t, arrival_s))
            self._last_t = t
        return self._emit()

    def _choose_reference(self, i: int, t: float) -> None:
        """Sample ``t`` of IMU ``i`` (not the reference) arrived: back to the pelvis as soon as it
        sends after the newest grid time; away from a reference ``max_wait_s`` behind ``t``."""
        if i == 0:
            if t > self._last_t:
                self._switch(0)
            return
        if self._first_t != self._first_t:
            self._first_t = t
        ref_h = self._hist[self._ref]
        if t - (ref_h[-1][0] if ref_h else self._first_t) > self.max_wait_s:
            self._switch(min(j for j in range(len(SEGMENTS)) if self._alive(j, t)))

    def _alive(self, j: int, t: float) -> bool:
        h = self._hist[j]
        return bool(h) and t - h[-1][0] <= self.max_wait_s

    def _switch(self, j: int) -> None:
        if j == self._ref:
            return
        log.info("grid reference %s -> %s", SEGMENTS[self._ref], SEGMENTS[j])
        self._ref = j
        self.reference_switches += 1
        for t, _, _ in self._hist[j]:  # its samples after the newest grid time join the queue
            if t > self._last_t:
                self._pending.append((t, math.nan))
                self._last_t = t

    def _emit(self) -> list[RawStep]:
        out = []
        hist = self._hist
        ref = self._ref
        while self._pending:
            t, arrival = self._pending[0]
            newest_ref = hist[ref][-1][0]
            ready = True
            for i in range(len(SEGMENTS)):
                h = hist[i]
                if i == ref or (h and h[-1][0] >= t):
                    continue
                if newest_ref - (h[-1][0] if h else t) > self.max_wait_s:
                    continue  # silent IMU: hold its last value
                ready = False
                break
            if not ready:
                break
            self._pending.popleft()
            acc = np.empty((len(SEGMENTS), 3))
            gyr = np.empty((len(SEGMENTS), 3))
            stale = []
            for i, h in enumerate(hist):
                while len(h) >= 2 and h[1][0] <= t:
                    h.popleft()
                if not h:
                    acc[i] = math.nan
                    gyr[i] = math.nan
                    stale.append(SEGMENTS[i])
                    continue
                t0, a0, g0 = h[0]
                if t0 >= t or len(h) == 1:
                    acc[i], gyr[i] = a0, g0
                    # held (behind t), or a reference that had no sample yet at a step queued earlier
                    if (t0 < t and i != ref) or (i == ref and t0 > t):
                        stale.append(SEGMENTS[i])
                    continue
                t1, a1, g1 = h[1]
                w = (t - t0) / (t1 - t0)
                acc[i] = a0 + w * (a1 - a0)
                gyr[i] = g0 + w * (g1 - g0)
            if stale:
                self.stale_steps += 1
            self.steps += 1
            out.append(RawStep(t, acc, gyr, arrival, tuple(stale)))
        return out


class FusionStage:
    """One :class:`~kinestream.fusion.OrientationFilter` per IMU, stepped on the grid.

    ``update(step)`` returns ``(R (7, 3, 3) IMU→nav, gyro bias (7, 3) rad/s, missing)``, or None when
    no IMU has a measurement. ``missing`` names the IMUs whose values at
    this step are not measurements: silent ones (``step.stale``) and ones whose filter has not started
    (an IMU absent from the start); their rows are placeholders (identity, zero bias) that the
    estimator must not use. The held values of a silent IMU are not filtered: its filter keeps its
    last state and, when samples return, treats the silence as a gap (no integration across it,
    attitude uncertainty inflated), so it re-converges instead of having integrated a frozen rate.
    """

    def __init__(self, params: FusionParams | None = None) -> None:
        self.filters = [OrientationFilter(params, seg) for seg in SEGMENTS]
        self.rejected_steps = 0

    def update(self, step: RawStep) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]] | None:
        t = step.t_s
        acc, gyr = step.acc.tolist(), step.gyr.tolist()
        stale = step.stale
        missing = []
        q = np.empty((len(SEGMENTS), 4))
        b = np.empty((len(SEGMENTS), 3))
        for i, f in enumerate(self.filters):
            seg = SEGMENTS[i]
            is_stale = bool(stale) and seg in stale
            if not is_stale:
                a, g = acc[i], gyr[i]
                f.step(t, a[0], a[1], a[2], g[0], g[1], g[2], 0)
            if not f.initialized:
                q[i] = (1.0, 0.0, 0.0, 0.0)  # identity placeholder
                b[i] = 0.0
                missing.append(seg)
                continue
            if is_stale:
                missing.append(seg)
            q[i] = f.q_wxyz
            b[i] = f.gyr_bias_rad_s
        if len(missing) == len(SEGMENTS):
            self.rejected_steps += 1
            return None
        # all seven rotation matrices in one call: quat_to_matrix on (7,) component arrays → (3, 3, 7)
        R = np.ascontiguousarray(np.moveaxis(quat_to_matrix(q.T), -1, 0))
        return R, b, tuple(missing)
