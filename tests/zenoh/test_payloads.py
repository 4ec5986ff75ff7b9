"""Angle payloads (JSON and packed), JSON conversion, UTC text, key helpers."""

from __future__ import annotations

import enum
import json
import math
from pathlib import Path

import numpy as np
import pytest

from kinestream.conventions import ANGLE_COLUMNS, JOINTS
from kinestream.records import CalibrationState, JointAngles
from kinestream.zenoh_io import (
    PACKED_SIZE,
    SCHEMA_ANGLES,
    BoxKeys,
    PayloadError,
    angles_array,
    angles_payload,
    angles_payload_problems,
    box_of_key,
    decode_angles,
    dumps,
    jsonable,
    pack_angles,
    parse_utc,
    unpack_angles,
    utc_iso,
)

UTC = 1_797_000_000.123  # 2026-12-12T...Z


def _angles(stage="refined") -> JointAngles:
    rng = np.random.default_rng(3)
    ang = rng.uniform(-90, 90, 18)
    ang[[4, 13]] = np.nan
    std = rng.uniform(0.1, 5, 18)
    std[0] = np.nan
    obs = rng.random(18) > 0.3
    return JointAngles(t_s=12.3456789, angles_deg=ang, std_deg=std, observable=obs, stage=stage,
                       calibration=CalibrationState.CALIBRATED)


def test_json_payload_fields_and_values():
    a = _angles()
    doc = angles_payload(a, "box1", 7, UTC)
    assert angles_payload_problems(doc) == []
    text = dumps(doc).decode()
    assert "NaN" not in text and "Infinity" not in text
    back = json.loads(text)
    assert back["schema"] == SCHEMA_ANGLES and back["seq"] == 7 and back["stage"] == "refined"
    assert back["time_s"] == pytest.approx(12.345679, abs=1e-9)
    assert back["utc"] == utc_iso(UTC) and back["calibration"] == "calibrated"
    assert list(back["angles_deg"]) == list(ANGLE_COLUMNS)
    got = angles_array(back)
    assert np.array_equal(np.isnan(got), np.isnan(a.angles_deg))
    np.testing.assert_allclose(got[~np.isnan(got)], a.angles_deg[~np.isnan(a.angles_deg)], atol=5e-4)
    for j in JOINTS:
        q = back["quality"][j.key]
        i = JOINTS.index(j) * 3
        assert q["observable"] == [bool(v) for v in a.observable[i:i + 3]]
        for k in range(3):
            ref = a.std_deg[i + k]
            if math.isnan(ref):
                assert q["std_deg"][k] is None
            else:
                assert q["std_deg"][k] == pytest.approx(ref, abs=5e-4)


def test_packed_round_trip_and_size():
    a = _angles("live")
    data = pack_angles(a, 123456, UTC)
    assert len(data) == PACKED_SIZE == 176
    doc = unpack_angles(data, "box9")
    assert angles_payload_problems(doc) == []
    assert doc["stage"] == "live" and doc["seq"] == 123456 and doc["box"] == "box9"
    assert doc["time_s"] == a.t_s and doc["utc"] == utc_iso(UTC)
    got = angles_array(doc)
    assert np.array_equal(np.isnan(got), np.isnan(a.angles_deg))
    np.testing.assert_allclose(got[~np.isnan(got)], a.angles_deg[~np.isnan(a.angles_deg)], atol=1e-4)
    assert [o for j in JOINTS for o in doc["quality"][j.key]["observable"]] == list(a.observable)
    assert decode_angles(data, "box9") == doc
    json_size = len(dumps(angles_payload(a, "box9", 123456, UTC)))
    assert json_size > 5 * PACKED_SIZE


@pytest.mark.parametrize("data", [b"", b"KSA1" + b"\x00" * 10, b"\xff\xfe", b"[1, 2]", b'{"schema": "x"}',
                                  b"KSA1" + b"\x07" * (PACKED_SIZE - 4)])
def test_decode_rejects_bad_payloads(data):
    with pytest.raises(PayloadError):
        decode_angles(data)


def test_problems_name_the_field():
    doc = angles_payload(_angles(), "b", 1, UTC)
    del doc["angles_deg"]["knee_flexion_l"]
    doc["quality"]["hip_r"]["observable"] = [1, 1, 1]
    doc["stage"] = "final"
    problems = angles_payload_problems(doc)
    assert any("angles_deg" in p for p in problems)
    assert any("quality.hip_r" in p for p in problems)
    assert any("stage 'final'" in p for p in problems)


def test_utc_text():
    assert utc_iso(0.0) == "1970-01-01T00:00:00.000Z"
    assert utc_iso(UTC).endswith(".123Z")
    assert parse_utc(utc_iso(UTC)) == pytest.approx(UTC, abs=1e-3)
    with pytest.raises(PayloadError, match="not an ISO 8601 time"):
        parse_utc("yesterday")


def test_jsonable():
    class Color(enum.Enum):
        RED = "red"

    doc = {"a": np.float32(1.5), "b": np.array([1.0, np.nan]), "c": Color.RED, "d": Path("/x"),
           "e": (np.int64(3), float("inf")), 4: CalibrationState.PROVISIONAL}
    assert jsonable(doc) == {"a": 1.5, "b": [1.0, None], "c": "red", "d": "/x", "e": [3, None],
                             "4": "provisional"}
    json.loads(dumps(doc))


def test_keys():
    k = BoxKeys("kinestream", "box1")
    assert k.angles == "kinestream/box1/angles" and k.angles_live == "kinestream/box1/angles/live"
    assert k.angles_for("live", packed=True) == "kinestream/box1/angles/live/packed"
    assert k.imu_status("foot_l") == "kinestream/box1/imu/foot_l/status"
    assert k.alive == "kinestream/box1/alive" and k.state("config") == "kinestream/box1/state/config"
    assert box_of_key("kinestream/box1/alive") == "box1"
    assert box_of_key("lab/ks/b2/alive", "lab/ks") == "b2"
    assert box_of_key("other/box1/alive") is None
