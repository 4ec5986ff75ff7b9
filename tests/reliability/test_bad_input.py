"""Bad configuration and bad files through the CLI: one clear line, non-zero exit, no traceback.

Every case runs the console entry point :func:`kinestream.cli.main` in-process with ``sys.argv`` set
(an exception other than :class:`~kinestream.errors.KinestreamError` escapes and fails the test) and
checks: exit code 2 (or 3 for calibration), exactly one ``kinestream: error:`` line on stderr naming
the file and the problem. A few cases also run as real ``python -m kinestream`` subprocesses to check
that no ``Traceback`` reaches the terminal.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from faultgen import write_capture

from kinestream.capture import MAGIC, CaptureReader

GOOD_TOML = """\
box_id = "box01"
[[ports]]
path = "/dev/null-pelvis"
protocol = "xbus"
segment = "pelvis"
"""


def _manifest_file(path: Path, manifest: dict) -> Path:
    blob = json.dumps(manifest).encode()
    path.write_bytes(MAGIC + struct.pack("<I", len(blob)) + blob)
    return path


def _cases(tmp: Path) -> dict[str, tuple[list[str], int, tuple[str, ...]]]:
    """name -> (CLI arguments, expected exit code, fragments the error line must contain)."""
    good = write_capture(tmp / "good.kcap", 0.2, segments=("pelvis", "thigh_r"))
    raw = good.read_bytes()
    (tmp / "magic.kcap").write_bytes(b"NOTACAP!" + raw[8:])
    (tmp / "header.kcap").write_bytes(MAGIC + b"\x10")
    (tmp / "manifest.kcap").write_bytes(raw[: len(MAGIC) + 4 + 10])
    _manifest_file(tmp / "proto.kcap", {"format": "kinestream-capture/1",
                                        "ports": [{"index": 0, "protocol": "canbus", "segment": "pelvis"}]})
    _manifest_file(tmp / "version.kcap", {"format": "kinestream-capture/2",
                                          "ports": [{"index": 0, "protocol": "xbus", "segment": "pelvis"}]})
    (tmp / "json.kcap").write_bytes(MAGIC + struct.pack("<I", 5) + b"{oops")
    (tmp / "bad.toml").write_text(GOOD_TOML + "baud = [\n")
    (tmp / "proto.toml").write_text(GOOD_TOML.replace('"xbus"', '"canbus"'))
    (tmp / "nopelvis.toml").write_text(GOOD_TOML.replace('"pelvis"', '"thigh_r"'))
    (tmp / "binary.toml").write_bytes(b"\xff\xfe\x00garbage")
    (tmp / "angles.csv").write_text("time_s,hip_flexion_r\n0.0,abc\n")
    truth = "time_s," + ",".join(f"c{i}" for i in range(18)) + "\n"
    (tmp / "truth.csv").write_text(truth)
    py = [sys.executable, "-m", "kinestream"]
    return {
        "wrong magic": (py + ["inspect", str(tmp / "magic.kcap")], 2, ("magic.kcap", "wrong magic")),
        "header cut": (py + ["inspect", str(tmp / "header.kcap")], 2, ("header.kcap", "cut short")),
        "manifest cut": (py + ["inspect", str(tmp / "manifest.kcap")], 2, ("manifest is cut short",)),
        "unknown protocol": (py + ["inspect", str(tmp / "proto.kcap")], 2, ("proto.kcap", "'canbus'",
                                                                            "xbus, khub")),
        "schema version": (py + ["inspect", str(tmp / "version.kcap")], 2, ("kinestream-capture/2",
                                                                           "kinestream-capture/1")),
        "manifest json": (py + ["inspect", str(tmp / "json.kcap")], 2, ("json.kcap", "not valid")),
        "missing capture": (py + ["inspect", str(tmp / "absent.kcap")], 2, ("absent.kcap", "no such file")),
        "directory": (py + ["inspect", str(tmp)], 2, ("folder holds no MT Manager",)),
        "replay bad capture": (py + ["replay", str(tmp / "magic.kcap"), "--pty", str(tmp / "pty")], 2,
                               ("magic.kcap", "wrong magic")),
        "bad toml": (py + ["record", str(tmp / "bad.toml"), "-o", str(tmp / "o1.kcap")], 2,
                     ("bad.toml", "TOML syntax error")),
        "config protocol": (py + ["record", str(tmp / "proto.toml"), "-o", str(tmp / "o2.kcap")], 2,
                            ("proto.toml", "ports[0].protocol", "'canbus'")),
        "config no pelvis": (py + ["record", str(tmp / "nopelvis.toml"), "-o", str(tmp / "o3.kcap")], 2,
                             ("nopelvis.toml", "pelvis")),
        "config not utf8": (py + ["record", str(tmp / "binary.toml"), "-o", str(tmp / "o4.kcap")], 2,
                            ("binary.toml", "UTF-8")),
        "missing config": (py + ["record", str(tmp / "absent.toml"), "-o", str(tmp / "o5.kcap")], 2,
                           ("absent.toml", "no such configuration file")),
        "record over existing": (py + ["record", str(tmp / "proto.toml").replace("proto", "ok"),
                                       "-o", str(good)], 2, ()),
        "bad angle csv": (py + ["evaluate", str(tmp / "angles.csv"), str(tmp / "truth.csv")], 2,
                          ("angles.csv",)),
        "bad fault option": (py + ["simulate", "treadmill", str(tmp / "sim"), "--faults", "lightning"], 2,
                             ("--faults", "'lightning'")),
    }


def _run_main(argv: list[str], capsys) -> tuple[int, str, str]:
    from kinestream.cli import main

    saved = sys.argv
    sys.argv = ["kinestream", *argv[3:]]
    try:
        main()
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.argv = saved
    out, err = capsys.readouterr()
    return code, out, err


def _problems(code: int, out: str, err: str, expected_code: int, fragments: tuple[str, ...]) -> list[str]:
    errors = [ln for ln in err.splitlines() if ln.startswith("kinestream: error:")]
    problems = []
    if code != expected_code:
        problems.append(f"exit {code}, expected {expected_code}")
    if "Traceback" in err or "Traceback" in out:
        problems.append("traceback printed")
    if len(errors) != 1:
        problems.append(f"{len(errors)} error lines")
    missing = [f for f in fragments if not errors or f not in errors[0]]
    if missing:
        problems.append(f"message lacks {missing}")
    return problems


def test_each_bad_input_gives_one_clear_line(tmp_path, capsys, monkeypatch):
    (tmp_path / "ok.toml").write_text(GOOD_TOML)
    monkeypatch.chdir(tmp_path)
    cases = _cases(tmp_path)
    capsys.readouterr()
    failures = []
    for name, (argv, code, fragments) in cases.items():
        got = _run_main(argv, capsys)
        problems = _problems(*got, code, fragments)
        if problems:
            failures.append(f"{name}: {'; '.join(problems)}\n    stderr: {got[2].strip()[:400]}")
    assert not failures, "\n".join(failures)
    # Nothing was created or overwritten by the refused commands.
    assert not any((tmp_path / f"o{i}.kcap").exists() for i in range(1, 6))
    assert CaptureReader(tmp_path / "good.kcap").manifest["software"] == "faultgen"


def test_no_traceback_reaches_the_terminal(tmp_path):
    cases = _cases(tmp_path)
    env = dict(os.environ, COLUMNS="200", NO_COLOR="1")
    for name in ("wrong magic", "bad toml", "unknown protocol"):
        argv, code, fragments = cases[name]
        res = subprocess.run(argv, capture_output=True, text=True, timeout=60, env=env, cwd=tmp_path)
        assert not _problems(res.returncode, res.stdout, res.stderr, code, fragments), (name, res.stderr)
        assert len([ln for ln in res.stderr.splitlines() if ln.strip()]) == 1, res.stderr


def test_capture_cut_inside_a_record_is_read_up_to_the_cut(tmp_path):
    """A capture cut mid-record (power loss) is not an error: every whole record is kept, the tail is
    reported (CLI: exit 0, one line naming the ignored bytes)."""
    good = write_capture(tmp_path / "good.kcap", 0.5, segments=("pelvis", "thigh_r"))
    raw = good.read_bytes()
    cut = tmp_path / "cut.kcap"
    cut.write_bytes(raw[:-30])
    whole = list(CaptureReader(good))
    reader = CaptureReader(cut)
    records = list(reader)
    assert records == whole[:-1]
    assert reader.truncated_bytes == len(whole[-1].data) + 14 - 30
    res = subprocess.run([sys.executable, "-m", "kinestream", "inspect", str(cut)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0 and "Traceback" not in res.stderr
    assert f"partial last record: {reader.truncated_bytes} bytes ignored" in res.stdout
    # 0.5 s at 200 Hz on both ports; the cut loses one pelvis/thigh sample at most.
    summary = [ln.split() for ln in res.stdout.splitlines() if ln.startswith(("pelvis", "thigh_r"))]
    assert {row[0]: int(row[1]) for row in summary} == {"pelvis": 100, "thigh_r": 99}


@pytest.mark.parametrize("content, fragment", [
    ("{not json", "not readable JSON"),
    (json.dumps({"format": "kinestream-calibration/2"}), "'kinestream-calibration/2'"),
    (json.dumps({"format": "kinestream-calibration/1", "vectors_m": {}}), "missing or malformed"),
    ("", "not readable JSON"),
])
def test_corrupt_calibration_file_is_one_clear_error(tmp_path, content, fragment):
    from kinestream.errors import CalibrationError
    from kinestream.estimator.calibration import load_calibration

    path = tmp_path / "cal.json"
    path.write_text(content)
    with pytest.raises(CalibrationError) as info:
        load_calibration(path)
    msg = str(info.value)
    assert fragment in msg and str(path) in msg and "\n" not in msg and "kinestream calibrate" in msg
    assert info.value.exit_code == 3
