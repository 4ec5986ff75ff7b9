"""docs/zenoh.md: its example payloads parse and match the schemas the code produces."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from kinestream.health import health_problems
from kinestream.zenoh_io import PACKED_SIZE, STATE_NAMES, angles_payload_problems

DOC = Path(__file__).resolve().parents[2] / "docs" / "zenoh.md"


def _examples() -> dict[str, dict]:
    blocks = re.findall(r"```json\n(.*?)```", DOC.read_text(), flags=re.S)
    docs = [json.loads(b) for b in blocks]
    return {d["schema"]: d for d in docs}


def test_every_payload_has_a_valid_example():
    ex = _examples()
    assert set(ex) == {"kinestream-angles/1", "kinestream-imu-status/1", "kinestream-health/1",
                       "kinestream-calibration/1", "kinestream-conventions/1"}
    assert angles_payload_problems(ex["kinestream-angles/1"]) == []
    assert health_problems(ex["kinestream-health/1"]) == []


def test_documented_state_names_and_packed_size_match_the_code():
    text = DOC.read_text()
    table = text.split("## Queryable")[1].split("```json")[0]
    names = re.findall(r"^\| `([a-z/]+)` \|", table, flags=re.M)
    assert tuple(names) == STATE_NAMES
    assert f"fixed {PACKED_SIZE}-byte" in text
    offsets = [int(m) for m in re.findall(r"^\| (\d+) \| ", text.split("### Compact binary option")[1],
                                          flags=re.M)]
    assert offsets == [0, 4, 5, 6, 8, 12, 20, 28, 100, 172] and 172 + 4 == PACKED_SIZE


@pytest.mark.parametrize("key", ["mode", "listen", "connect", "multicast_scouting", "prefix", "lease_ms",
                                 "binary_angles", "queue_size"])
def test_every_setting_is_documented(key):
    assert f"| `{key}` |" in DOC.read_text()
