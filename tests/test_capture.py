"""Tests of the .kcap capture writer and reader."""

from __future__ import annotations

import json
import struct

import pytest

from kinestream.capture import MAGIC, CaptureReader, CaptureRecord, CaptureWriter
from kinestream.errors import RecordingError

PORTS = [
    {"index": 0, "segment": "pelvis", "protocol": "xbus", "baud": 921600},
    {"index": 1, "protocol": "khub", "baud": 921600, "sensors": {"0": "thigh_r"}},
]


def _write(path, records, **kw):
    with CaptureWriter(path, PORTS, **kw) as w:
        for r in records:
            w.write(*r)


def test_roundtrip_keeps_bytes_order_and_manifest(tmp_path):
    path = tmp_path / "a.kcap"
    recs = [(1000 + i * 7, i % 2, bytes(range(i % 256)) * (i % 5)) for i in range(300)]
    _write(path, recs, extra_manifest={"start_utc": "2026-01-01T00:00:00Z"})
    r = CaptureReader(path)
    assert r.manifest["format"] == "kinestream-capture/1"
    assert r.manifest["start_utc"] == "2026-01-01T00:00:00Z"
    assert r.ports == PORTS
    got = list(r)
    assert got == [CaptureRecord(*x) for x in recs]
    assert r.truncated_bytes == 0


def test_small_read_chunks_give_same_records(tmp_path):
    path = tmp_path / "a.kcap"
    recs = [(i, 0, b"\xfa" * (i % 40)) for i in range(100)]
    _write(path, recs)
    r = CaptureReader(path)
    assert list(r.records(chunk_bytes=7)) == list(r)


def test_never_overwrites(tmp_path):
    path = tmp_path / "a.kcap"
    _write(path, [(1, 0, b"x")])
    size = path.stat().st_size
    with pytest.raises(RecordingError, match="exists"):
        CaptureWriter(path, PORTS)
    assert path.stat().st_size == size


def test_unknown_port_rejected(tmp_path):
    with CaptureWriter(tmp_path / "a.kcap", PORTS) as w, pytest.raises(RecordingError, match="port 5"):
        w.write(1, 5, b"x")


@pytest.mark.parametrize("cut", [1, 5, 13, 14, 15, 20])
def test_partial_last_record_is_counted(tmp_path, cut):
    path = tmp_path / "a.kcap"
    recs = [(i, 0, b"abcdef") for i in range(10)]
    _write(path, recs)
    data = path.read_bytes()
    path.write_bytes(data[:-cut])
    r = CaptureReader(path)
    got = list(r)
    assert got == [CaptureRecord(*x) for x in recs[:-1]]
    assert r.truncated_bytes == 20 - cut  # one record is 14 header + 6 data bytes


def test_data_flushed_while_open(tmp_path):
    path = tmp_path / "a.kcap"
    w = CaptureWriter(path, PORTS, flush_s=0.0)
    w.write(5, 0, b"hello")
    assert list(CaptureReader(path)) == [CaptureRecord(5, 0, b"hello")]
    w.close()


def _raw(path, magic=MAGIC, manifest=b'{"format": "kinestream-capture/1", "ports": []}'):
    path.write_bytes(magic + struct.pack("<I", len(manifest)) + manifest)
    return path


def test_bad_files_raise_recording_error(tmp_path):
    with pytest.raises(RecordingError, match="wrong magic"):
        CaptureReader(_raw(tmp_path / "a.kcap", magic=b"NOTACAP\0"))
    with pytest.raises(RecordingError, match="not valid UTF-8 JSON"):
        CaptureReader(_raw(tmp_path / "b.kcap", manifest=b"{nope"))
    other = json.dumps({"format": "kinestream-capture/9", "ports": PORTS}).encode()
    with pytest.raises(RecordingError, match="unknown capture format"):
        CaptureReader(_raw(tmp_path / "c.kcap", manifest=other))
    with pytest.raises(RecordingError, match="non-empty list"):
        CaptureReader(_raw(tmp_path / "d.kcap"))
    with pytest.raises(RecordingError, match="no such file"):
        CaptureReader(tmp_path / "missing.kcap")


def test_reads_shared_recording_header(recordings_dir):
    r = CaptureReader(recordings_dir / "s01-home" / "recording.kcap")
    assert [p["segment"] for p in r.ports][0] == "pelvis"
    assert len(r.ports) == 7
    first = next(iter(r))
    assert first.data[:2] == b"\xfa\xff"
