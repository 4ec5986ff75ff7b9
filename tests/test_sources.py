"""Sources on the shared reference recordings: counts, zero errors, aligned time base."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from kinestream.capture import CaptureReader
from kinestream.conventions import SEGMENTS
from kinestream.drivers.khub import cobs_decode
from kinestream.drivers.xbus import MID_MTDATA2, XbusParser
from kinestream.errors import RecordingError
from kinestream.sources import CaptureSource, SegmentData, load_recording, open_recording

ERROR_KEYS = ("dropped_bytes", "bad_checksums", "counter_gaps", "duplicates", "invalid", "clock_jumps")


def _independent_counts(path) -> dict[str, int]:
    """Messages per segment counted without the sample decoders (framing + CRC only)."""
    reader = CaptureReader(path)
    data: dict[int, bytearray] = {p["index"]: bytearray() for p in reader.ports}
    for rec in reader:
        data[rec.port] += rec.data
    counts: dict[str, int] = {}
    for p in reader.ports:
        raw = bytes(data[p["index"]])
        if p["protocol"] == "xbus":
            msgs = XbusParser().feed(raw)
            counts[p["segment"]] = sum(m.mid == MID_MTDATA2 for m in msgs)
        else:
            for chunk in raw.split(b"\x00"):
                frame = cobs_decode(chunk) if chunk else None
                crc_ok = frame and zlib.crc32(frame[:40]) == int.from_bytes(frame[40:], "little")
                if crc_ok and len(frame) == 44:
                    seg = p["sensors"][str(frame[2])]
                    counts[seg] = counts.get(seg, 0) + 1
    return counts


_CACHE: dict = {}


def _load(path):
    if path not in _CACHE:
        _CACHE[path] = load_recording(path)
    return _CACHE[path]


@pytest.fixture(scope="module", params=["s01-treadmill", "s02-treadmill"])
def loaded(request, recordings_dir):
    path = recordings_dir / request.param / "recording.kcap"
    return path, _load(path)


def test_all_segments_counts_and_no_errors(loaded):
    path, rec = loaded
    assert set(rec.segments) == set(SEGMENTS)
    expected = _independent_counts(path)
    for seg, d in rec.segments.items():
        assert len(d) == expected[seg], seg
        for key in ERROR_KEYS:
            assert rec.stats[seg][key] == 0, (seg, key)
        assert abs(d.rate_hz - 200.0) < 0.05, (seg, d.rate_hz)
        assert d.acc_m_s2.shape == (len(d), 3) and d.gyr_rad_s.shape == (len(d), 3)
        assert np.all(d.flags == 0)
        assert np.all(np.diff(d.seq) == 1)
    assert rec.meta["truncated_bytes"] == 0


def test_pelvis_is_the_time_base(loaded):
    _, rec = loaded
    p = rec.segments["pelvis"]
    assert p.t_s[0] == 0.0
    np.testing.assert_allclose(p.t_s, p.t_device_s - p.t_device_s[0], atol=1e-12)
    assert rec.stats["pelvis"]["clock_reference"]


def test_aligned_times_uniform_and_overlapping(loaded):
    _, rec = loaded
    p = rec.segments["pelvis"]
    for seg, d in rec.segments.items():
        dt = np.diff(d.t_s)
        # Uniform 200 Hz on the pelvis clock: relative drifts are ~1e-4 at most, no steps.
        assert np.all(np.abs(dt - 0.005) < 1e-5), (seg, dt.min(), dt.max())
        # Devices start within a fraction of a second of each other and end together.
        assert abs(d.t_s[0] - p.t_s[0]) < 0.5 and abs(d.t_s[-1] - p.t_s[-1]) < 0.05, seg
        assert abs(rec.stats[seg]["drift_ppm"]) < 200.0


def _jerk_lag_ms(a, b, t0, t1):
    """Lag (ms) maximising the correlation of |d acc| of two segments in [t0, t1)."""
    grid = np.arange(t0, t1, 0.0005)

    def jerk(d):
        return np.interp(grid, d.t_s[1:], np.linalg.norm(np.diff(d.acc_m_s2, axis=0), axis=1))

    x, y = jerk(a), jerk(b)
    x -= x.mean()
    y -= y.mean()
    lags = np.arange(-30, 31)
    cc = [np.dot(x[30:-30], np.roll(y, k)[30:-30]) for k in lags]
    return lags[int(np.argmax(cc))] * 0.5


def test_foot_and_shank_impacts_stay_simultaneous(recordings_dir):
    """Heel-strike ringing reaches foot and shank of one leg together; drift errors would make the
    lag between them grow over the recording (devices differ by up to ~100 ppm = 18 ms / 3 min)."""
    rec = _load(recordings_dir / "s01-treadmill" / "recording.kcap")
    for side in ("r", "l"):
        foot, shank = rec.segments[f"foot_{side}"], rec.segments[f"shank_{side}"]
        lags = [_jerk_lag_ms(foot, shank, t, t + 20.0) for t in (5.0, 50.0, 95.0)]
        assert max(abs(v) for v in lags) <= 2.0, (side, lags)


def test_source_stream_is_time_ordered(recordings_dir):
    with open_recording(recordings_dir / "s02-treadmill" / "recording.kcap") as src:
        assert isinstance(src, CaptureSource)
        assert set(src.segments) == set(SEGMENTS)
        t = np.array([s.t_s for s in src])
    assert len(t) == 7 * 12000
    assert np.all(np.diff(t) >= 0)


def test_segment_map_renames(recordings_dir):
    path = recordings_dir / "s02-treadmill" / "recording.kcap"
    src = open_recording(path, segment_map={"foot_r": "foot_l", "foot_l": "foot_r"})
    assert src.segments.index("foot_l") == SEGMENTS.index("foot_r")


def test_unknown_suffix_and_missing(tmp_path):
    with pytest.raises(RecordingError, match="no such file"):
        open_recording(tmp_path / "nothing.bin")
    (tmp_path / "x.csv").write_text("a,b\n")
    with pytest.raises(RecordingError, match="unknown recording type"):
        open_recording(tmp_path / "x.csv")


@pytest.mark.parametrize("protocol", ["xbus", "khub"])
def test_synthetic_capture_roundtrip(tmp_path, protocol):
    """Split messages, drifting clocks, all seven segments: every sample out, in time order."""
    from kinestream.bench.drivers import synth_records
    from kinestream.capture import CaptureWriter

    ports, records = synth_records(protocol, seconds=6.0, seed=3)
    path = tmp_path / "s.kcap"
    with CaptureWriter(path, ports) as w:
        for r in records:
            w.write(*r)
    src = open_recording(path)
    t = np.array([s.t_s for s in src])
    assert len(t) == 7 * 1200 and np.all(np.diff(t) >= 0)
    for seg, st in src.stats.items():
        assert st["samples"] == 1200, seg
        assert all(st[k] == 0 for k in ERROR_KEYS), seg


def _gyro_vs_truth_lags_ms(seg: SegmentData, t_truth, rate_truth, windows):
    """Lag (ms) between a segment's gyro (projected on its best axis) and a truth angle rate, per
    15 s window, from the cross-correlation peak on a 0.5 ms grid refined by a parabola."""
    x_at_truth = np.stack([np.interp(t_truth, seg.t_s, seg.gyr_rad_s[:, k]) for k in range(3)], axis=1)
    axis, *_ = np.linalg.lstsq(x_at_truth, rate_truth, rcond=None)
    step, n_lag = 0.0005, 60
    out = []
    for t0 in windows:
        grid = np.arange(t0, t0 + 15.0, step)
        a = np.interp(grid, seg.t_s, seg.gyr_rad_s @ axis)
        b = np.interp(grid, t_truth, rate_truth)
        a, b = a - a.mean(), b - b.mean()
        core = a[n_lag:-n_lag]
        cc = np.array([np.dot(core, b[n_lag + k : len(b) - n_lag + k]) for k in range(-n_lag, n_lag + 1)])
        i = int(np.argmax(cc))
        frac = 0.0
        if 0 < i < len(cc) - 1:
            frac = 0.5 * (cc[i - 1] - cc[i + 1]) / (cc[i - 1] - 2 * cc[i] + cc[i + 1])
        out.append((i - n_lag + frac) * step * 1e3)
    return np.array(out)


def _lag_trend_ppm(windows, lags_ms):
    return float(np.polyfit(np.asarray(windows) + 7.5, lags_ms, 1)[0] * 1e3)  # ms/s -> ppm


def test_aligned_thigh_time_follows_the_truth_clock(recordings_dir):
    """truth.csv is on the pelvis clock. thigh_l of s01 runs ~100 ppm off the pelvis clock (10 ms over
    the recording); after alignment the lag between its gyro and the true hip flexion rate must not
    trend. The same data on the unaligned device clock must show the trend (the check can fail)."""
    folder = recordings_dir / "s01-treadmill"
    rec = _load(folder / "recording.kcap")
    truth = np.genfromtxt(folder / "truth.csv", delimiter=",", names=True)
    t = truth["time_s"]
    rate = np.gradient(np.radians(truth["hip_flexion_l"]), t)
    d = rec.segments["thigh_l"]
    windows = (5.0, 25.0, 45.0, 65.0, 85.0, 100.0)
    lags = _gyro_vs_truth_lags_ms(d, t, rate, windows)
    assert abs(_lag_trend_ppm(windows, lags)) < 35.0, lags
    assert np.all(np.abs(lags) < 20.0), lags
    raw = SegmentData(d.t_s[0] + d.t_device_s - d.t_device_s[0], d.acc_m_s2, d.gyr_rad_s, d.flags, d.seq)
    assert abs(_lag_trend_ppm(windows, _gyro_vs_truth_lags_ms(raw, t, rate, windows))) > 60.0


def test_portset_and_merger_give_the_capture_source_stream(tmp_path):
    """The live building blocks (PortSet + TimeMerger) produce exactly what CaptureSource reads."""
    from kinestream.bench.drivers import synth_records
    from kinestream.capture import CaptureWriter
    from kinestream.sources import PortSet, TimeMerger

    ports, records = synth_records("xbus", seconds=4.0, seed=5)
    path = tmp_path / "s.kcap"
    with CaptureWriter(path, ports) as w:
        for r in records:
            w.write(*r)
    from_file = [(s.segment, s.seq, s.t_s) for s in open_recording(path)]
    live, merger, got = PortSet(ports), TimeMerger(), []
    for r in records:
        got += merger.push(live.feed(r.host_ns, r.port, r.data), live.pending)
    got += merger.push(live.flush()) + merger.drain()
    assert [(s.segment, s.seq, s.t_s) for s in got] == from_file
    assert len(got) == 7 * 800
