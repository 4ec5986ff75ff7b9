"""APDM Opal .h5 and Xsens MT Manager text importers."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from kinestream.drivers.importers import read_apdm_h5, read_mtmanager
from kinestream.errors import RecordingError
from kinestream.records import SampleFlag
from kinestream.sources import ArraySource, load_recording, open_recording

LABELS = {"1001": "Sacrum", "1002": "Right Thigh", "XI-000123": "Left Tibia", "1004": "Right Foot",
          "1005": "Sternum"}


def _apdm(path, version=5.0, labels=LABELS, gyro=True, n=256, drop=(), t0_us=1_491_925_666_000_000):
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        f.attrs["FileFormatVersion"] = version
        sensors = f.create_group("Sensors")
        for k, (sid, label) in enumerate(labels.items()):
            g = sensors.create_group(sid)
            keep = np.array([i not in drop for i in range(n)]) if label == "Right Thigh" else np.ones(n, bool)
            start = t0_us + (0 if label == "Sacrum" else 7812 * (k % 2))  # one sample later for some
            t = (start + np.round(np.arange(n) * 1e6 / 128)).astype(np.uint64)[keep]
            g.create_dataset("Accelerometer", data=rng.normal(0, 1, (keep.sum(), 3)) + [0, 0, 9.81])
            if gyro:
                g.create_dataset("Gyroscope", data=rng.normal(0, 0.1, (keep.sum(), 3)))
            g.create_dataset("Time", data=t)
            cfg = g.create_group("Configuration")
            cfg.attrs["Label 0"] = np.bytes_(label + "\0")
    return path


def test_apdm_v5_segments_time_and_gaps(tmp_path):
    path = _apdm(tmp_path / "rec.h5", drop=(100, 101, 102))
    rec = read_apdm_h5(path)
    assert list(rec.segments) == ["pelvis", "thigh_r", "shank_l", "foot_r"]  # Sternum skipped
    pel, thi = rec.segments["pelvis"], rec.segments["thigh_r"]
    assert pel.t_s[0] == 0.0
    np.testing.assert_allclose(np.diff(pel.t_s), 1 / 128, atol=1e-6)
    assert abs(thi.t_s[0] - 7812e-6) < 1e-9  # common clock: offset kept, not removed
    assert len(thi) == 253 and rec.stats["thigh_r"]["counter_gaps"] == 3
    assert thi.flags[100] & SampleFlag.GAP_BEFORE and thi.seq[100] == 103
    assert abs(rec.stats["pelvis"]["rate_hz"] - 128) < 0.01
    assert rec.stats["shank_l"]["sensor"] == "XI-000123"


def test_apdm_via_open_recording_and_segment_map(tmp_path):
    path = _apdm(tmp_path / "rec.h5")
    src = open_recording(path, segment_map={"Sternum": "thigh_l"})
    assert isinstance(src, ArraySource) and "thigh_l" in src.segments
    t = np.array([s.t_s for s in src])
    assert len(t) == 5 * 256 and np.all(np.diff(t) >= 0)
    assert len(load_recording(path).segments) == 4


def test_apdm_errors(tmp_path):
    with pytest.raises(RecordingError, match="version 4.0"):
        read_apdm_h5(_apdm(tmp_path / "v4.h5", version=4.0))
    with pytest.raises(RecordingError, match="no Gyroscope"):
        read_apdm_h5(_apdm(tmp_path / "nogyr.h5", gyro=False))
    with pytest.raises(RecordingError, match="both map to segment"):
        read_apdm_h5(_apdm(tmp_path / "dup.h5", labels={"1": "Sacrum", "2": "Lumbar"}))
    with pytest.raises(RecordingError, match="no sensor maps"):
        read_apdm_h5(_apdm(tmp_path / "none.h5", labels={"1": "Head"}))
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(RecordingError, match="not a readable HDF5"):
        read_apdm_h5(tmp_path / "junk.h5")


def _mt_text(path, counters, rate_line="// Update Rate: 100.0Hz", gyro=True):
    cols = ["PacketCounter", "SampleTimeFine", "Acc_X", "Acc_Y", "Acc_Z"] + (
        ["Gyr_X", "Gyr_Y", "Gyr_Z"] if gyro else []) + ["Mat[1][1]"]
    lines = ["// Start Time: Unknown", rate_line, "// Firmware Version: 4.0.2", "\t".join(cols)]
    for c in counters:
        vals = [f"{c % 65536:05d}", ""] + [f"{0.1 * c:.6f}", "0.5", "9.81"]
        vals += ["0.01", "-0.02", f"{0.001 * c:.6f}"] if gyro else []
        lines.append("\t".join(vals + ["1.0"]) + "\t")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_mtmanager_counter_wrap_gaps_duplicates(tmp_path):
    counters = list(range(65530, 65536)) + [65536, 65537, 65537, 65540, 65541]
    _mt_text(tmp_path / "MT_0001_000-000_00B4AAAA.txt", counters)
    _mt_text(tmp_path / "MT_0001_000-000_00B4BBBB.txt", list(range(65532, 65542)))
    rec = read_mtmanager(tmp_path, segment_map={"00B4AAAA": "pelvis", "00b4bbbb": "thigh_r"})
    pel, thi = rec.segments["pelvis"], rec.segments["thigh_r"]
    np.testing.assert_allclose(pel.t_s, (np.array([0, 1, 2, 3, 4, 5, 6, 7, 10, 11])) / 100.0)
    assert rec.stats["pelvis"]["duplicates"] == 1 and rec.stats["pelvis"]["counter_gaps"] == 2
    assert pel.flags[8] & SampleFlag.GAP_BEFORE
    assert thi.t_s[0] == pytest.approx(0.02)  # same counter clock as the pelvis
    np.testing.assert_allclose(thi.gyr_rad_s[:, 2], 0.001 * np.arange(65532, 65542), atol=1e-6)


def test_mtmanager_errors(tmp_path):
    f = _mt_text(tmp_path / "a_00B4AAAA.txt", range(5), gyro=False)
    with pytest.raises(RecordingError, match="no gyroscope"):
        read_mtmanager(f, segment_map={"00B4AAAA": "pelvis"})
    g = _mt_text(tmp_path / "b_00B4CCCC.txt", range(5), rate_line="// nothing")
    with pytest.raises(RecordingError, match="pass rate_hz"):
        read_mtmanager(g, segment_map={"00B4CCCC": "pelvis"})
    given = read_mtmanager(g, segment_map={"00B4CCCC": "pelvis"}, rate_hz=50.0)
    assert given.segments["pelvis"].rate_hz == 50.0
    with pytest.raises(RecordingError, match="no file maps"):
        read_mtmanager(g)


def test_mtmanager_real_exports(shared_dir):
    real = shared_dir / "realdata"
    legs = {"upperLeg": "thigh_r", "lowerLeg": "shank_r"}
    rec = load_recording(real / "skinematics_xsens", segment_map=legs)
    assert set(rec.segments) == {"thigh_r", "shank_r"}
    for d in rec.segments.values():
        assert len(d) == 3511 and d.rate_hz == pytest.approx(120.0)
        assert abs(np.linalg.norm(d.acc_m_s2[:50], axis=1).mean() - 9.81) < 0.5  # standing start
    pair = load_recording(real / "opensense_example" / "xsens_2imu_031",
                          segment_map={"00B421AF": "shank_r", "00B4227B": "thigh_r"})
    assert len(pair.segments["shank_r"]) == 3369 and pair.segments["shank_r"].rate_hz == pytest.approx(100.0)
    with pytest.raises(RecordingError, match="no gyroscope"):
        load_recording(real / "opensense_example" / "walk_8imu")  # segments from the OpenSense XML
