"""Timing separate from reading: wrap any sample iterator to release samples in real time.

``paced(source, speed=1.0)`` yields each :class:`~kinestream.records.ImuSample` no earlier than its
output time ``t_s`` (s) scaled by ``1/speed`` after the first sample, so a recording replayed at
``--speed 1.0`` goes through exactly the same code as at ``--speed max`` (no wrapper) or live.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator

from kinestream.records import ImuSample


def parse_speed(text: str) -> float | None:
    """``"max"`` -> None (as fast as possible); a positive number -> that factor of real time.

    Raises:
        ValueError: anything else (the message says what is accepted).
    """
    t = str(text).strip().lower()
    if t in ("max", "inf", "unlimited"):
        return None
    try:
        v = float(t)
    except ValueError:
        raise ValueError(f"speed {text!r} is neither 'max' nor a number (e.g. 1.0 for real time)") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"speed {text!r} must be a positive factor of real time (or 'max')")
    return v


def paced(samples: Iterable[ImuSample], speed: float | None = 1.0,
          clock: Callable[[], float] = time.monotonic,
          sleep: Callable[[float], None] = time.sleep) -> Iterator[ImuSample]:
    """Release samples at ``speed`` × real time of their ``t_s`` (None: no pacing).

    Samples with a NaN ``t_s`` pass straight through. A sample that is already late is released at
    once (the schedule does not slip: later samples keep their own deadlines).
    """
    if speed is None:
        yield from samples
        return
    t0 = wall0 = None
    for s in samples:
        t = s.t_s
        if t == t:  # not NaN
            if t0 is None:
                t0, wall0 = t, clock()
            else:
                wait = wall0 + (t - t0) / speed - clock()
                if wait > 0:
                    sleep(wait)
        yield s
