"""Tests of the Xbus framer, MTData2 codec and per-port sample decoder."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinestream.drivers.xbus import (
    MID_ERROR,
    MID_MTDATA2,
    XbusMessage,
    XbusParser,
    XbusSampleDecoder,
    decode_mtdata2,
    encode_message,
    encode_mtdata2,
)
from kinestream.records import SampleFlag


def _stream(n, start_counter=0, start_stf=0, float64=False, period=50):
    msgs = []
    for k in range(n):
        acc = (0.1 * k, -0.2, 9.81)
        gyr = (0.01, 0.02 * k, -0.03)
        msgs.append(encode_mtdata2(start_counter + k, start_stf + period * k, acc, gyr, 0, float64))
    return msgs


def test_message_checksum_rule_and_fields():
    m = encode_message(0x01, b"\x12\x34\x56\x78")
    assert m[:4] == b"\xfa\xff\x01\x04"
    assert sum(m[1:]) % 256 == 0
    assert XbusParser().feed(m) == [XbusMessage(0x01, b"\x12\x34\x56\x78", 0xFF)]


def test_extended_length_roundtrip():
    payload = bytes(range(256)) * 3
    m = encode_message(MID_MTDATA2, payload)
    assert m[3] == 0xFF and int.from_bytes(m[4:6], "big") == len(payload)
    assert XbusParser().feed(m) == [XbusMessage(MID_MTDATA2, payload)]
    short = encode_message(0x42, b"\x03")
    assert len(short) == 6


@pytest.mark.parametrize("float64", [False, True])
def test_mtdata2_fields(float64):
    m = encode_mtdata2(65535, 4_294_967_290, (1.5, -2.0, 9.81), (0.1, 0.2, -0.3), 0x100, float64)
    (msg,) = XbusParser().feed(m)
    f = decode_mtdata2(msg.payload)
    assert f.packet_counter == 65535 and f.sample_time_fine == 4_294_967_290 and f.status == 0x100
    tol = 1e-12 if float64 else 1e-6
    np.testing.assert_allclose(f.acc_m_s2, (1.5, -2.0, 9.81), atol=tol)
    np.testing.assert_allclose(f.gyr_rad_s, (0.1, 0.2, -0.3), atol=tol)
    assert not f.unknown_ids and not f.malformed


def test_unknown_data_id_is_skipped_by_size():
    payload = b"\x20\x30\x05abcde" + decode_payload_of(encode_mtdata2(7, 350, (0, 0, 1), (0, 0, 0)))
    f = decode_mtdata2(payload)
    assert f.unknown_ids == [0x2030] and f.packet_counter == 7 and f.acc_m_s2 == (0.0, 0.0, 1.0)
    assert decode_mtdata2(payload[:-3]).malformed


def decode_payload_of(msg: bytes) -> bytes:
    return XbusParser().feed(msg)[0].payload


def test_garbage_and_bad_checksum_resync():
    msgs = _stream(5)
    bad = bytearray(msgs[2])
    bad[10] ^= 0x40
    data = b"\x00\xfa\x13garbage" + msgs[0] + msgs[1] + bytes(bad) + msgs[3] + b"\xfa\xff" + msgs[4]
    p = XbusParser()
    got = p.feed(data)
    assert [decode_mtdata2(m.payload).packet_counter for m in got] == [0, 1, 3, 4]
    assert p.stats.bad_checksums >= 1
    assert p.stats.dropped_bytes == len(data) - sum(len(m) for i, m in enumerate(msgs) if i != 2)


def test_split_across_feeds():
    data = b"".join(_stream(20))
    p = XbusParser()
    got = []
    for i in range(0, len(data), 7):
        got += p.feed(data[i : i + 7])
    assert len(got) == 20 and p.stats.dropped_bytes == 0 and p.pending_bytes == 0


def test_decoder_unwraps_counter_and_time():
    dec = XbusSampleDecoder("thigh_r")
    samples = dec.feed(b"".join(_stream(300, start_counter=65400, start_stf=2**32 - 5000)))
    assert len(samples) == 300
    assert [s.seq for s in samples] == list(range(300))
    np.testing.assert_allclose([s.t_device_s for s in samples], np.arange(300) * 0.005, atol=1e-9)
    assert all(s.flags == SampleFlag.NONE for s in samples)
    assert all(math.isnan(s.t_s) for s in samples)
    assert samples[0].segment == "thigh_r"
    np.testing.assert_allclose(samples[3].acc_m_s2, (0.3, -0.2, 9.81), atol=1e-6)


def test_gaps_duplicates_and_flags():
    msgs = _stream(10)
    sat = encode_mtdata2(10, 500, (0, 0, 9.8), (0, 0, 0), status=1 << 9)
    nan = encode_mtdata2(11, 550, (math.nan, 0, 9.8), (0, 0, 0))
    stream = msgs[0] + msgs[1] + msgs[1] + msgs[5] + msgs[4] + msgs[6] + sat + nan
    dec = XbusSampleDecoder("pelvis")
    s = dec.feed(stream)
    assert [x.seq for x in s] == [0, 1, 1, 5, 5, 6, 10, 11]
    assert s[2].flags & SampleFlag.DUPLICATE
    assert s[3].flags & SampleFlag.GAP_BEFORE and s[4].flags & SampleFlag.DUPLICATE
    assert s[6].flags & SampleFlag.GAP_BEFORE and s[6].flags & SampleFlag.SATURATED
    assert s[7].flags & SampleFlag.INVALID and not s[7].valid
    c = dec.counters()
    assert c["counter_gaps"] == 3 + 3 and c["duplicates"] == 2 and c["saturated"] == 1
    assert c["invalid"] == 1 and c["clock_jumps"] == 0


def test_counter_wrap_during_long_gap_resolved_by_time():
    dec = XbusSampleDecoder("pelvis")
    a = encode_mtdata2(100, 1000, (0, 0, 9.8), (0, 0, 0))
    b = encode_mtdata2(101, 1000 + 50 * 65537, (0, 0, 9.8), (0, 0, 0))  # 65537 samples later
    s = dec.feed(a + b)
    assert s[1].seq == 65537 and dec.stats.counter_gaps == 65536


def test_clock_jump_restarts_and_stays_monotonic():
    dec = XbusSampleDecoder("pelvis")
    s = dec.feed(b"".join(_stream(50, start_counter=1000, start_stf=900_000)) + b"".join(_stream(5)))
    assert s[50].flags & SampleFlag.CLOCK_JUMP
    assert dec.stats.clock_jumps == 1
    t = np.array([x.t_device_s for x in s])
    assert np.all(np.diff(t) > 0) and np.allclose(np.diff(t[50:]), 0.005)
    assert [x.seq for x in s[49:]] == list(range(49, 55))


def test_other_messages_counted():
    dec = XbusSampleDecoder("pelvis")
    out = dec.feed(encode_message(MID_ERROR, b"\x04") + encode_message(0x3E) + _stream(1)[0])
    assert len(out) == 1 and dec.stats.other_messages == 2 and dec.stats.error_messages == 1
