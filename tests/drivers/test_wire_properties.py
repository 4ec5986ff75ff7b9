"""Property tests of the wire parsers: chunking, garbage and bit flips (Xbus float32/float64, khub)."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kinestream.drivers.khub import KhubParser, encode_frame
from kinestream.drivers.xbus import XbusSampleDecoder, encode_mtdata2

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


def _xbus_messages(n, float64):
    rng = np.random.default_rng(n)
    return [
        encode_mtdata2(60000 + k, 4_294_960_000 + 50 * k, rng.normal(0, 5, 3), rng.normal(0, 2, 3),
                       status=0, float64=float64)
        for k in range(n)
    ]


def _khub_frames(n):
    rng = np.random.default_rng(n)
    return [encode_frame(k % 3, 2**32 - 5 + k // 3, 10_000 + 5000 * (k // 3), rng.normal(0, 5, 3),
                         rng.normal(0, 2, 3)) for k in range(n)]


def _key(samples):
    return [(s.segment, s.seq, round(s.t_device_s, 9), tuple(s.acc_m_s2), tuple(s.gyr_rad_s), int(s.flags))
            for s in samples]


def _feed_xbus(chunks):
    dec = XbusSampleDecoder("pelvis")
    out = []
    for c in chunks:
        out += dec.feed(c)
    return out + dec.flush(), dec


def _feed_khub(chunks):
    p = KhubParser({0: "pelvis", 1: "thigh_r", 2: "foot_l"})
    out = []
    for c in chunks:
        out += p.feed(c)
    return out + p.flush(), p


def _same_except_lost(got, expected):
    """Same samples: values exact; per segment, seq and device time relative to its first sample."""
    assert [k[:1] + k[3:5] for k in got] == [k[:1] + k[3:5] for k in expected]
    for seg in {k[0] for k in expected}:
        g = [k for k in got if k[0] == seg]
        e = [k for k in expected if k[0] == seg]
        assert [k[1] - g[0][1] for k in g] == [k[1] - e[0][1] for k in e]
        np.testing.assert_allclose([k[2] - g[0][2] for k in g], [k[2] - e[0][2] for k in e], atol=1e-9)


def _split(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    return [data[a:b] for a, b in zip([0] + points, points + [len(data)], strict=True)]


@SETTINGS
@given(cuts=st.lists(st.integers(0, 10_000), max_size=40), float64=st.booleans())
def test_xbus_any_chunking_same_samples(cuts, float64):
    data = b"".join(_xbus_messages(30, float64))
    whole, _ = _feed_xbus([data])
    parts, dec = _feed_xbus(_split(data, cuts))
    assert len(whole) == 30
    assert _key(parts) == _key(whole)
    assert dec.parser.stats.dropped_bytes == 0


@SETTINGS
@given(garbage=st.lists(st.binary(min_size=0, max_size=40), min_size=31, max_size=31),
       float64=st.booleans(), cuts=st.lists(st.integers(0, 10_000), max_size=10))
def test_xbus_garbage_is_skipped_and_counted(garbage, float64, cuts):
    msgs = _xbus_messages(30, float64)
    clean, _ = _feed_xbus([b"".join(msgs)])
    data = b"".join(g + m for g, m in zip(garbage, msgs + [b""], strict=True))
    got, dec = _feed_xbus(_split(data, cuts))
    assert _key(got) == _key(clean)
    assert dec.parser.stats.dropped_bytes == sum(len(g) for g in garbage)


@SETTINGS
@given(which=st.integers(0, 29), byte=st.integers(0, 10_000), bit=st.integers(0, 7), float64=st.booleans())
def test_xbus_bit_flip_caught_by_checksum(which, byte, bit, float64):
    msgs = _xbus_messages(30, float64)
    clean, _ = _feed_xbus([b"".join(msgs)])
    bad = bytearray(msgs[which])
    i = 4 + byte % (len(bad) - 5)  # inside the payload: only the checksum can catch it
    bad[i] ^= 1 << bit
    got, dec = _feed_xbus([b"".join(msgs[:which]) + bytes(bad) + b"".join(msgs[which + 1 :])])
    expected = [k for j, k in enumerate(_key(clean)) if j != which]
    _same_except_lost(_key(got), expected)
    assert dec.parser.stats.bad_checksums >= 1
    assert dec.stats.counter_gaps == (1 if 0 < which < 29 else 0)  # a lost first/last one is unseen


@SETTINGS
@given(cuts=st.lists(st.integers(0, 10_000), max_size=40))
def test_khub_any_chunking_same_samples(cuts):
    data = b"".join(_khub_frames(45))
    whole, _ = _feed_khub([data])
    parts, p = _feed_khub(_split(data, cuts))
    assert len(whole) == 45
    assert _key(parts) == _key(whole)
    assert p.stats.dropped_bytes == 0


@SETTINGS
@given(garbage=st.lists(st.binary(min_size=0, max_size=60), min_size=45, max_size=45),
       cuts=st.lists(st.integers(0, 10_000), max_size=10))
def test_khub_garbage_is_skipped_and_counted(garbage, cuts):
    frames = _khub_frames(45)
    clean, _ = _feed_khub([b"".join(frames)])
    data = b"".join(g + f for g, f in zip(garbage, frames, strict=True))
    got, p = _feed_khub(_split(data, cuts))
    assert _key(got) == _key(clean)
    assert p.stats.dropped_bytes == sum(len(g) for g in garbage)


@SETTINGS
@given(which=st.integers(0, 44), byte=st.integers(0, 10_000), bit=st.integers(0, 7))
def test_khub_bit_flip_caught_by_crc(which, byte, bit):
    frames = _khub_frames(45)
    clean, _ = _feed_khub([b"".join(frames)])
    bad = bytearray(frames[which])
    bad[byte % (len(bad) - 1)] ^= 1 << bit  # anywhere except the delimiter
    got, p = _feed_khub([b"".join(frames[:which]) + bytes(bad) + b"".join(frames[which + 1 :])])
    expected = [k for j, k in enumerate(_key(clean)) if j != which]
    _same_except_lost(_key(got), expected)
    assert p.stats.bad_crc + p.stats.bad_length >= 1
