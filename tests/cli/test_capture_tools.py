"""``kinestream inspect`` on a shared recording and on a damaged synthetic capture."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from kinestream.capture import CaptureWriter
from kinestream.cli import app
from kinestream.conventions import SEGMENTS
from kinestream.drivers.xbus import encode_mtdata2


def test_inspect_json_on_shared_recording(recordings_dir):
    path = recordings_dir / "s01-home" / "recording.kcap"
    res = CliRunner().invoke(app, ["inspect", str(path), "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert list(out["segments"]) == list(SEGMENTS)
    for seg, d in out["segments"].items():
        assert abs(d["rate_hz"] - 200.0) < 0.05, seg
        assert abs(d["device_rate_hz"] - 200.0) < 1e-6, seg  # nominal on the device's own clock
        assert d["duration_s"] > 179.0
        for key in ("dropped_bytes", "bad_checksums", "counter_gaps", "duplicates"):
            assert d[key] == 0, (seg, key)
        assert abs(d["drift_ppm"]) < 200.0 and abs(d["offset_s"]) < 0.5
    assert out["segments"]["pelvis"]["drift_ppm"] == 0.0


def test_inspect_table_reports_damage(tmp_path):
    path = tmp_path / "bad.kcap"
    ports = [{"index": 0, "segment": "pelvis", "protocol": "xbus"}]
    with CaptureWriter(path, ports) as w:
        for k in range(400):
            if k == 100:
                continue  # one lost sample
            msg = encode_mtdata2(k, 1000 + 50 * k, (0, 0, 9.81), (0, 0, 0))
            if k == 200:
                msg = msg[:-1] + bytes([(msg[-1] + 1) & 0xFF])  # bad checksum: lost too
            w.write(10_000_000 + 5_000_000 * k, 0, b"\x01\x02" + msg)
    res = CliRunner().invoke(app, ["inspect", str(path), "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)["segments"]["pelvis"]
    assert d["samples"] == 398 and d["counter_gaps"] == 2 and d["bad_checksums"] == 1
    assert d["dropped_bytes"] == 2 * 399 + len(encode_mtdata2(0, 0, (0, 0, 0), (0, 0, 0)))
    table = CliRunner().invoke(app, ["inspect", str(path)])
    assert table.exit_code == 0 and "pelvis" in table.stdout and "398" in table.stdout


def test_inspect_bad_file_is_one_line_error(tmp_path):
    bad = tmp_path / "x.kcap"
    bad.write_bytes(b"not a capture at all")
    res = CliRunner().invoke(app, ["inspect", str(bad)])
    assert res.exit_code != 0
    assert "wrong magic" in str(res.exception)


def test_inspect_mt_manager_export_with_map(shared_dir):
    folder = shared_dir / "realdata" / "opensense_example" / "xsens_2imu_031"
    args = ["inspect", str(folder), "--json", "--map", "00B421AF=shank_r", "--map", "00B4227B=thigh_r"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["format"] == "mtmanager-text"
    assert {k: v["samples"] for k, v in out["segments"].items()} == {"thigh_r": 3369, "shank_r": 3369}
    bad = CliRunner().invoke(app, ["inspect", str(folder), "--map", "nonsense"])
    assert bad.exit_code != 0 and "KEY=SEGMENT" in str(bad.exception)
