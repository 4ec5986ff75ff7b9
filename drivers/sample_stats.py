"""Counters of one sensor's sample stream, shared by every protocol decoder."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass
class SampleStats:
    """What a decoder saw of one sensor's samples (counts; link-level counters live in the parsers)."""

    samples: int = 0  #: ImuSamples produced (duplicates included, flagged)
    counter_gaps: int = 0  #: samples lost, from counter / sequence steps > 1
    gap_events: int = 0  #: places where one or more samples were lost
    duplicates: int = 0  #: repeated or stale (out-of-order) samples
    invalid: int = 0  #: samples flagged INVALID (missing or non-finite acc/gyr)
    saturated: int = 0  #: samples flagged SATURATED
    clock_jumps: int = 0  #: device/hub clock or counter restarts

    def as_dict(self) -> dict[str, int]:
        """The counters as a flat dict (field name -> count)."""
        return asdict(self)
