"""Box configuration: the example file, every error case's one-line message, CLI exit codes."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest

from kinestream.config import load_config
from kinestream.conventions import SEGMENTS
from kinestream.errors import ConfigError
from kinestream.zenoh_io import ZenohSettings

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "deploy" / "example.toml"


def _xbus(segment: str, path: str | None = None, extra: str = "") -> str:
    path = path or f"/dev/serial/by-id/usb-Xsens_{segment}-if00-port0"
    return f'[[ports]]\npath = "{path}"\nprotocol = "xbus"\nsegment = "{segment}"\n{extra}\n'


def _write(tmp_path: Path, text: str, name: str = "box.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _seven(extra_top: str = "") -> str:
    return 'box_id = "b1"\n' + extra_top + "".join(_xbus(s) for s in SEGMENTS)


def test_example_config_loads_and_its_zenoh_table_is_valid():
    cfg = load_config(EXAMPLE, zenoh_validator=ZenohSettings.from_table)
    assert cfg.box_id == "box01"
    assert [p.segment for p in cfg.ports] == list(SEGMENTS)
    assert all(p.protocol == "xbus" and p.baud == 921600 and p.output_rate_hz == 200 for p in cfg.ports)
    assert all(p.path.startswith("/dev/serial/by-id/") for p in cfg.ports)
    assert cfg.missing_segments == ()
    z = ZenohSettings.from_table(cfg.zenoh_table, cfg.box_id)
    assert (z.mode, z.listen, z.multicast_scouting, z.prefix) == (
        "router", ["tcp/127.0.0.1:7447"], False, "kinestream")
    assert cfg.estimator.lag_s == 4.0 and cfg.estimator.keyframe_rate_hz == 5.0
    assert cfg.output.csv == EXAMPLE.parent / "angles.csv"
    assert cfg.output.rate_hz == 100.0
    # zenoh_table is a copy: changing it does not change the configuration.
    cfg.zenoh_table["mode"] = "peer"
    assert cfg.zenoh["mode"] == "router"


def test_example_khub_variant_loads(tmp_path):
    # The commented hub variant, uncommented, replaces the seven Xbus ports.
    lines = EXAMPLE.read_text().splitlines()
    i = lines.index("# [[ports]]")
    block = [line[2:] for line in lines[i:] if line.startswith("# ")][:6]
    text = EXAMPLE.read_text()
    rest = text[text.index("[output]"):]
    cfg = load_config(_write(tmp_path, 'box_id = "box01"\n' + "\n".join(block) + "\n\n" + rest))
    (port,) = cfg.ports
    assert port.protocol == "khub" and port.name == "hub0"
    assert port.sensors == dict(enumerate(SEGMENTS))
    assert cfg.segments == SEGMENTS
    entry = port.manifest_entry(0)
    assert entry["sensors"] == {str(i): s for i, s in enumerate(SEGMENTS)} and "segment" not in entry


def test_paths_are_kept_as_written_and_files_resolved_next_to_the_config(tmp_path):
    missing = "/dev/serial/by-id/usb-not-plugged-in"
    text = ('box_id = "b1"\n' + _xbus("pelvis", missing)
            + '[output]\ncsv = "out/a.csv"\n[estimator]\nstate_dir = "st"\ncalibration = "/abs/cal.json"\n')
    cfg = load_config(_write(tmp_path, text))
    assert cfg.ports[0].path == missing  # not resolved, not checked
    assert cfg.output.csv == tmp_path.resolve() / "out" / "a.csv"
    assert cfg.estimator.state_dir == tmp_path.resolve() / "st"
    assert cfg.estimator.calibration == Path("/abs/cal.json")
    assert cfg.ports[0].name == "pelvis"


def test_missing_segments_warn_but_load(tmp_path, caplog):
    text = 'box_id = "b1"\n' + _xbus("pelvis") + _xbus("thigh_r")
    with caplog.at_level(logging.WARNING, logger="kinestream.config"):
        cfg = load_config(_write(tmp_path, text))
    assert cfg.missing_segments == ("thigh_l", "shank_r", "shank_l", "foot_r", "foot_l")
    assert any("thigh_l, shank_r, shank_l, foot_r, foot_l" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize(
    "text, must_contain",
    [
        # unknown key at the top, with the closest valid key suggested and the valid ones listed
        (_seven('boxid = "x"\n'),
         ["boxid: unknown key", "did you mean 'box_id'?", "valid keys here: box_id"]),
        # unknown key in a port table
        ('box_id = "b1"\n' + _xbus("pelvis", extra="baudrate = 115200"),
         ["ports[0].baudrate: unknown key", "did you mean 'baud'?", "output_rate_hz"]),
        # output_rate_hz is an Xbus key, not valid on a hub port
        ('box_id = "b1"\n[[ports]]\nname = "hub0"\npath = "/dev/x"\nprotocol = "khub"\n'
         'sensors = { 0 = "pelvis" }\noutput_rate_hz = 100\n',
         ["ports[0].output_rate_hz: unknown key", "valid keys here: name, path, protocol, baud, sensors"]),
        (_seven() + '[estimator]\nlag = 2.0\n',
         ["estimator.lag: unknown key", "did you mean 'lag_s'?"]),
        ('box_id = "b1"\n[[ports]]\npath = "/dev/x"\nprotocol = "xbuss"\nsegment = "pelvis"\n',
         ["ports[0].protocol: unknown protocol 'xbuss'", "did you mean 'xbus'?", "xbus, khub"]),
        ('box_id = "b1"\n' + _xbus("pelvis", "/dev/ttyUSB0") + _xbus("thigh_r", "/dev/ttyUSB0"),
         ["ports[1].path: /dev/ttyUSB0 is already used by ports[0]", "own device path"]),
        ('box_id = "b1"\n' + _xbus("pelvis") + _xbus("pelvis", "/dev/other"),
         ["ports[1]: segment 'pelvis' is already served by ports[0] (pelvis)"]),
        # a segment on a hub and on an Xbus port
        ('box_id = "b1"\n' + _xbus("pelvis") + '[[ports]]\nname = "hub0"\npath = "/dev/hub"\n'
         'protocol = "khub"\nsensors = { 0 = "thigh_r", 1 = "pelvis" }\n',
         ["segment 'pelvis' is already served by ports[0]"]),
        ('box_id = "b1"\n' + _xbus("thigh_r"), ["ports: no IMU on the pelvis", "pelvis IMU is required"]),
        ('box_id = "b1"\n' + _xbus("thigh_right"),
         ["unknown segment 'thigh_right'", "did you mean 'thigh_r'?"]),
        ('box_id = "b1"\n' + _xbus("pelvis", extra="baud = -5"),
         ["ports[0].baud: expected a positive integer"]),
        ('box_id = "b1"\n' + _xbus("pelvis", extra='name = "imu"') + _xbus("thigh_r", extra='name = "imu"'),
         ["ports[1].name: 'imu' is already used by ports[0]"]),
        ('box_id = "b1"\n[[ports]]\npath = "/dev/x"\nprotocol = "khub"\nsensors = { 0 = "pelvis" }\n',
         ["ports[0].name: missing for a khub port"]),
        ('box_id = "b1"\n[[ports]]\nname = "hub0"\npath = "/dev/x"\nprotocol = "khub"\n'
         'sensors = { 16 = "pelvis" }\n', ["ports[0].sensors.16: sensor index is not an integer 0..15"]),
        ('box_id = "b1"\n', ["ports: no ports configured", "[[ports]]"]),
        ("".join(_xbus(s) for s in SEGMENTS), ["box_id: missing"]),
        ('box_id = "b1"\n' + _xbus("pelvis") + '[zenoh]\nmode = "router"\n[output]\nrate_hz = 0\n',
         ["output.rate_hz: expected a positive number"]),
    ],
)
def test_config_errors_are_one_line_naming_key_and_fix(tmp_path, text, must_contain):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(str(path) + ": ")
    for part in must_contain:
        assert part in msg, msg


def test_toml_syntax_error_names_the_line(tmp_path):
    path = _write(tmp_path, 'box_id = "b1"\n\n[[ports]]\npath = "/dev/x\nprotocol = "xbus"\n')
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert "TOML syntax error" in msg and "line 4" in msg and "\n" not in msg


def test_unreadable_files(tmp_path):
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_config(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="is a directory"):
        load_config(tmp_path)
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b'box_id = "b\xe91"\n')
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(bad)


def test_zenoh_validator_hook_errors_propagate(tmp_path):
    path = _write(tmp_path, _seven() + '[zenoh]\nmode = "broker"\n')
    assert load_config(path).zenoh == {"mode": "broker"}  # stored raw without a validator
    with pytest.raises(ConfigError, match="zenoh.mode"):
        load_config(path, zenoh_validator=ZenohSettings.from_table)


def test_cli_reports_config_error_in_one_line_without_traceback(tmp_path):
    path = _write(tmp_path, _seven('boxid = "x"\n'))
    proc = subprocess.run(
        [sys.executable, "-m", "kinestream", "record", str(path), "-o", str(tmp_path / "o.kcap"),
         "--duration", "1"],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == ConfigError.exit_code
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert lines == [f"kinestream: error: {path}: boxid: unknown key; did you mean 'box_id'? "
                     "valid keys here: box_id, ports, output, zenoh, estimator"]
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "o.kcap").exists()
