"""The soak benchmark's looped source and its flatness summary (the long run itself is a benchmark)."""

from __future__ import annotations

import numpy as np
from faultgen import Fault, write_capture

from kinestream.bench.soak import LoopedRecordings, summarise


def test_looped_recordings_give_one_continuous_stream(tmp_path):
    a = write_capture(tmp_path / "a.kcap", 2.0, segments=("pelvis", "thigh_r"))
    b = write_capture(tmp_path / "b.kcap", 1.0, [Fault("thigh_r", "garbage", at=50, count=10)],
                      segments=("pelvis", "thigh_r"))
    src = LoopedRecordings([a, b], hours=7.0 / 3600)  # 7 s: a, b, a, b, then part of a
    samples = list(src)
    assert src.laps == 5
    for seg in ("pelvis", "thigh_r"):
        t = np.array([s.t_s for s in samples if s.segment == seg])
        assert np.all(np.diff(t) > 0), seg  # never backwards, also across lap boundaries
        assert np.all(np.diff(t) < 0.006), seg  # and no hole: one sample period at each seam
        assert 6.99 <= t[-1] <= 7.0
    # per-segment counters are summed over the laps: the garbage of b, twice
    assert 2 <= src.stats["thigh_r"]["dropped_bytes"] <= 20 and src.stats["pelvis"]["dropped_bytes"] == 0
    assert src.errors() == src.stats["thigh_r"]["dropped_bytes"]


def _row(h, rss, update, errors=0, failures=0):
    return {"data_h": h, "rss_mb": rss, "update_ms": update, "source_errors": errors, "grid_skipped": 0,
            "smoother_failures": failures, "smoother_restarts": 0, "laps": int(h * 12)}


def test_summary_tells_flat_from_growing():
    flat = summarise([_row(h, 250.0 + 0.1 * (h % 2), 2.0) for h in np.arange(0.0, 4.01, 0.25)])
    assert "flat" in flat[0] and "flat" in flat[1] and "(flat)" in flat[2]
    leak = summarise([_row(h, 250.0 + 20 * h, 2.0 + h, errors=int(h * 10)) for h in np.arange(0, 4.01, 0.25)])
    assert "GROWING" in leak[0] and "GROWING" in leak[1] and "GROWING" in leak[2]
