"""Tests of COBS and the khub frame parser."""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest

from kinestream.drivers.khub import (
    FRAME_BYTES,
    KhubParser,
    cobs_decode,
    cobs_encode,
    encode_frame,
)
from kinestream.records import SampleFlag

SENSORS = {0: "pelvis", 1: "thigh_r"}


@pytest.mark.parametrize(
    "data",
    [b"", b"\x00", b"\x00\x00", b"\x11\x22\x00\x33", bytes(range(1, 255)), bytes(range(256)) * 2,
     b"\x01" * 254 + b"\x00", b"\x01" * 253],
)
def test_cobs_roundtrip(data):
    enc = cobs_encode(data)
    assert 0 not in enc
    assert cobs_decode(enc) == data


def test_cobs_rejects_invalid():
    assert cobs_decode(b"\x05\x01\x02") is None  # block runs past the end
    assert cobs_decode(b"\x03\x00\x01") is None  # zero inside


def test_frame_layout_and_crc():
    wire = encode_frame(1, 7, 123_456_789, (1.0, 2.0, 9.81), (0.1, 0.2, 0.3), flags=1)
    assert wire[-1] == 0 and 0 not in wire[:-1]
    frame = cobs_decode(wire[:-1])
    assert len(frame) == FRAME_BYTES == 44
    assert frame[0] == 1 and frame[1] == 1 and frame[2] == 1 and frame[3] == 1
    assert int.from_bytes(frame[4:8], "little") == 7
    assert int.from_bytes(frame[8:16], "little") == 123_456_789
    assert zlib.crc32(frame[:40]) == int.from_bytes(frame[40:], "little")


def _frames(n, sensors=(0, 1), seq0=0, t0=10_000_000):
    out = []
    for k in range(n):
        for s in sensors:
            out.append(encode_frame(s, seq0 + k, t0 + 5000 * k, (0.0, s, 9.81), (0.01 * k, 0, 0)))
    return out


def test_parse_samples_one_clock():
    p = KhubParser(SENSORS)
    samples = p.feed(b"".join(_frames(50)))
    assert len(samples) == 100
    pel = [s for s in samples if s.segment == "pelvis"]
    thi = [s for s in samples if s.segment == "thigh_r"]
    np.testing.assert_allclose([s.t_device_s for s in pel], np.arange(50) * 0.005, atol=1e-9)
    np.testing.assert_allclose([s.t_device_s for s in thi], np.arange(50) * 0.005, atol=1e-9)
    assert [s.seq for s in thi] == list(range(50))
    assert all(math.isnan(s.t_s) and s.flags == SampleFlag.NONE for s in samples)
    np.testing.assert_allclose(thi[3].acc_m_s2, (0, 1, 9.81), atol=1e-6)


def test_bad_frames_counted_and_dropped():
    good = _frames(6, sensors=(0,))
    corrupt = bytearray(good[1])
    corrupt[20] ^= 0x08 if corrupt[20] != 0x08 else 0x01
    v2 = encode_frame(0, 2, 10_010_000, (0, 0, 9.8), (0, 0, 0), version=2)
    other = encode_frame(0, 2, 10_010_000, (0, 0, 9.8), (0, 0, 0), type_=7)
    short = cobs_encode(b"\x01\x01\x00") + b"\x00"
    unknown = encode_frame(9, 0, 10_010_000, (0, 0, 9.8), (0, 0, 0))
    stream = good[0] + bytes(corrupt) + v2 + other + short + unknown + b"".join(good[2:])
    p = KhubParser(SENSORS)
    s = p.feed(stream)
    assert [x.seq for x in s] == [0, 2, 3, 4, 5]
    assert s[1].flags & SampleFlag.GAP_BEFORE
    st = p.stats
    assert (st.bad_crc, st.bad_version, st.other_types, st.bad_length, st.unknown_sensors) == (1, 1, 1, 1, 1)
    assert p.counters(0)["counter_gaps"] == 1


def test_seq_wrap_duplicate_saturation_and_nan():
    frames = _frames(4, sensors=(0,), seq0=2**32 - 2)
    sat = encode_frame(0, 2, 10_020_000, (0, 0, 9.8), (0, 0, 0), flags=1)
    nan = encode_frame(0, 3, 10_025_000, (0, math.inf, 9.8), (0, 0, 0))
    p = KhubParser(SENSORS)
    s = p.feed(b"".join(frames) + frames[3] + sat + nan)
    assert [x.seq for x in s] == [0, 1, 2, 3, 3, 4, 5]
    assert s[4].flags & SampleFlag.DUPLICATE
    assert s[5].flags & SampleFlag.SATURATED and s[6].flags & SampleFlag.INVALID


def test_hub_restart_sets_clock_jump_and_keeps_time_monotonic():
    a = _frames(10, t0=50_000_000)
    b = _frames(10, seq0=0, t0=1000)
    p = KhubParser(SENSORS)
    s = p.feed(b"".join(a) + b"".join(b))
    assert s[20].flags & SampleFlag.CLOCK_JUMP and s[21].flags & SampleFlag.CLOCK_JUMP
    assert not any(x.flags & SampleFlag.DUPLICATE for x in s)
    assert [x.seq for x in s if x.segment == "thigh_r"] == list(range(20))
    pel = np.array([x.t_device_s for x in s if x.segment == "pelvis"])
    assert np.all(np.diff(pel) > 0)
