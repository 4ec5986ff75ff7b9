"""Box configuration: one TOML file describes one capture box (ports, outputs, Zenoh, estimator).

Layout (see ``deploy/example.toml``)::

    box_id = "box01"

    [[ports]]                      # one table per serial port
    name = "pelvis"                # optional for xbus (default: the segment); used for symlinks, logs
    path = "/dev/serial/by-id/usb-Xsens_..."
    protocol = "xbus"              # "xbus" (one IMU per port) or "khub" (a hub of many IMUs)
    baud = 921600
    segment = "pelvis"             # xbus only
    output_rate_hz = 200           # xbus only: rate set during the device configuration, Hz

    [[ports]]
    name = "hub0"                  # required for khub
    path = "/dev/serial/by-id/usb-..."
    protocol = "khub"
    sensors = { 0 = "pelvis", 1 = "thigh_r" }   # hub sensor index -> segment

    [output]                       # csv / mot / capture paths, rate_hz (Hz; absent = pelvis IMU rate)
    [zenoh]                        # raw table, validated by kinestream.zenoh_io (``zenoh_validator``)
    [estimator]                    # lag_s (s), keyframe_rate_hz, calibration, state_dir

Rules, each violation a one-line :class:`~kinestream.errors.ConfigError` naming the file, the key
and the fix:

- unknown keys (the valid ones are listed and the closest is suggested), wrong types, unknown
  protocol or segment, a port path or a segment used twice, a port name used twice;
- the **pelvis** IMU is required: the output time base is the pelvis IMU's clock
  (conventions.md, "Time"), so a box without it cannot produce angles;
- any other missing segment is allowed (the joints that need it are reported as NaN) but is
  logged as a warning and listed in :attr:`BoxConfig.missing_segments`.

Port paths are kept exactly as written (``/dev/serial/by-id/...`` symlinks included): nothing is
resolved or opened at load time, because a port may be unplugged when the box starts. Relative
file paths in ``[output]`` and ``[estimator]`` are taken relative to the folder of the
configuration file (joined only, never checked for existence).
"""

from __future__ import annotations

import difflib
import logging
import math
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kinestream.conventions import SEGMENTS
from kinestream.errors import ConfigError

log = logging.getLogger(__name__)

PROTOCOLS: tuple[str, ...] = ("xbus", "khub")
DEFAULT_BAUD = 921600
DEFAULT_XBUS_RATE_HZ = 200
#: Largest hub sensor index (protocols.md §2: up to 16 IMUs).
MAX_KHUB_SENSOR = 15
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")

_TOP_KEYS = ("box_id", "ports", "output", "zenoh", "estimator")
_XBUS_KEYS = ("name", "path", "protocol", "baud", "segment", "output_rate_hz")
_KHUB_KEYS = ("name", "path", "protocol", "baud", "sensors")
_OUTPUT_KEYS = ("csv", "mot", "capture", "rate_hz")
_ESTIMATOR_KEYS = ("lag_s", "keyframe_rate_hz", "calibration", "state_dir")


@dataclass(frozen=True)
class PortConfig:
    """One serial port of the box.

    Attributes:
        name: short identifier (letters, digits, ``_.-``), unique in the box; the replayer names
            its pty symlink after it. Defaults to the segment for an Xbus port.
        path: device path exactly as configured (e.g. ``/dev/serial/by-id/...``), not resolved.
        protocol: ``"xbus"`` or ``"khub"``.
        baud: line rate, bit/s.
        segment: the segment of the single IMU on an Xbus port (``None`` for khub).
        sensors: khub sensor index -> segment (empty for Xbus).
        output_rate_hz: Xbus only: sample rate requested in SetOutputConfiguration, Hz.
    """

    name: str
    path: str
    protocol: str
    baud: int = DEFAULT_BAUD
    segment: str | None = None
    sensors: dict[int, str] = field(default_factory=dict)
    output_rate_hz: int | None = None

    @property
    def segments(self) -> tuple[str, ...]:
        """Segments served by this port."""
        if self.protocol == "xbus":
            return (self.segment,) if self.segment else ()
        return tuple(self.sensors[k] for k in sorted(self.sensors))

    def manifest_entry(self, index: int) -> dict:
        """The capture-manifest entry of this port (protocols.md §3) at port ``index``."""
        entry: dict[str, Any] = {"index": index, "protocol": self.protocol, "baud": self.baud,
                                 "name": self.name, "path": self.path}
        if self.protocol == "xbus":
            entry["segment"] = self.segment
        else:
            entry["sensors"] = {str(k): v for k, v in sorted(self.sensors.items())}
        return entry


@dataclass(frozen=True)
class OutputConfig:
    """Where the angles go.

    Attributes:
        csv: angle CSV path (conventions.md columns), or ``None``.
        mot: OpenSim ``.mot`` path, or ``None``.
        capture: ``.kcap`` path recording the raw ports alongside, or ``None``.
        rate_hz: output rate, Hz; ``None`` means every pelvis sample.
    """

    csv: Path | None = None
    mot: Path | None = None
    capture: Path | None = None
    rate_hz: float | None = None


@dataclass(frozen=True)
class EstimatorConfig:
    """Estimator settings.

    Attributes:
        lag_s: fixed-lag window of the streaming smoother, s (``kinestream run --lag-s`` overrides it).
        keyframe_rate_hz: body-model keyframes per second.
        calibration: calibration file to start from, or ``None`` (self-calibrate).
        state_dir: folder for persisted estimator state (calibration updates, checkpoints).
    """

    lag_s: float = 4.0
    keyframe_rate_hz: float = 5.0
    calibration: Path | None = None
    state_dir: Path = Path("state")


@dataclass(frozen=True)
class BoxConfig:
    """A whole box, as loaded by :func:`load_config`.

    Attributes:
        box_id: identifier of the box (used in Zenoh keys and capture manifests).
        ports: the serial ports, in file order (their position is the capture port index).
        output: :class:`OutputConfig`.
        zenoh: the raw ``[zenoh]`` table (validated by the Zenoh module, not here).
        estimator: :class:`EstimatorConfig`.
        source: the file it was loaded from (``None`` if built in code).
    """

    box_id: str
    ports: list[PortConfig]
    output: OutputConfig = field(default_factory=OutputConfig)
    zenoh: dict = field(default_factory=dict)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    source: Path | None = None

    @property
    def zenoh_table(self) -> dict:
        """A deep copy of the raw ``[zenoh]`` table, for the Zenoh module to validate and use."""
        return _deep_copy(self.zenoh)

    @property
    def segments(self) -> tuple[str, ...]:
        """Configured segments, in :data:`~kinestream.conventions.SEGMENTS` order."""
        have = {s for p in self.ports for s in p.segments}
        return tuple(s for s in SEGMENTS if s in have)

    @property
    def missing_segments(self) -> tuple[str, ...]:
        """Segments of the seven with no configured IMU."""
        have = set(self.segments)
        return tuple(s for s in SEGMENTS if s not in have)

    def manifest_ports(self) -> list[dict]:
        """Capture-manifest entries of all ports (index = position in :attr:`ports`)."""
        return [p.manifest_entry(i) for i, p in enumerate(self.ports)]


def _deep_copy(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _deep_copy(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_deep_copy(v) for v in value]
    return value


class _Ctx:
    """Builds error messages that name the file and the key."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def error(self, key: str, problem: str, fix: str) -> ConfigError:
        return ConfigError(f"{self.path}: {key}: {problem}; {fix}")

    def check_keys(self, table: Mapping, valid: tuple[str, ...], where: str) -> None:
        for key in table:
            if key not in valid:
                close = difflib.get_close_matches(str(key), valid, n=1, cutoff=0.5)
                hint = f"did you mean '{close[0]}'? " if close else ""
                full = f"{where}.{key}" if where else str(key)
                raise self.error(full, "unknown key",
                                 f"{hint}valid keys here: {', '.join(valid)}")


def _suggest(value: str, valid: tuple[str, ...]) -> str:
    close = difflib.get_close_matches(value, valid, n=1, cutoff=0.5)
    return f"did you mean '{close[0]}'? " if close else ""


def _opt_str(ctx: _Ctx, table: Mapping, key: str, where: str) -> str | None:
    value = table.get(key)
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise ctx.error(f"{where}.{key}", f"expected a non-empty string, got {value!r}",
                        "write it in double quotes")
    return value


def _positive(ctx: _Ctx, table: Mapping, key: str, where: str, default, integer: bool):
    value = table.get(key, default)
    if value is None:
        return None
    kind = "a positive integer" if integer else "a positive number"
    ok_type = isinstance(value, int) if integer else isinstance(value, int | float)
    if isinstance(value, bool) or not ok_type or not math.isfinite(value) or value <= 0:
        raise ctx.error(f"{where}.{key}", f"expected {kind}, got {value!r}", f"set {key} to {kind}")
    return int(value) if integer else float(value)


def _path(ctx: _Ctx, table: Mapping, key: str, where: str, base: Path) -> Path | None:
    value = _opt_str(ctx, table, key, where)
    if value is None:
        return None
    p = Path(value).expanduser()
    return p if p.is_absolute() else base / p


def _segment(ctx: _Ctx, value: Any, key: str) -> str:
    if not isinstance(value, str) or value not in SEGMENTS:
        hint = _suggest(value, SEGMENTS) if isinstance(value, str) else ""
        raise ctx.error(key, f"unknown segment {value!r}", f"{hint}use one of {', '.join(SEGMENTS)}")
    return value


def _parse_port(ctx: _Ctx, i: int, table: Any) -> PortConfig:
    where = f"ports[{i}]"
    if not isinstance(table, dict):
        raise ctx.error(where, "expected a table", "write each port as a [[ports]] table")
    protocol = table.get("protocol")
    if protocol is None:
        raise ctx.error(f"{where}.protocol", "missing", f"set protocol to one of {', '.join(PROTOCOLS)}")
    if protocol not in PROTOCOLS:
        hint = _suggest(protocol, PROTOCOLS) if isinstance(protocol, str) else ""
        raise ctx.error(f"{where}.protocol", f"unknown protocol {protocol!r}",
                        f"{hint}use one of {', '.join(PROTOCOLS)}")
    ctx.check_keys(table, _XBUS_KEYS if protocol == "xbus" else _KHUB_KEYS, where)
    path = _opt_str(ctx, table, "path", where)
    if path is None:
        raise ctx.error(f"{where}.path", "missing", "set path to the device, e.g. /dev/serial/by-id/...")
    baud = _positive(ctx, table, "baud", where, DEFAULT_BAUD, integer=True)
    name = _opt_str(ctx, table, "name", where)
    if protocol == "xbus":
        if "segment" not in table:
            raise ctx.error(f"{where}.segment", "missing", f"set segment to one of {', '.join(SEGMENTS)}")
        segment = _segment(ctx, table["segment"], f"{where}.segment")
        rate = _positive(ctx, table, "output_rate_hz", where, DEFAULT_XBUS_RATE_HZ, integer=True)
        if rate > 0xFFFF:
            raise ctx.error(f"{where}.output_rate_hz", f"{rate} Hz does not fit the u16 rate field",
                            "use a rate the device supports, e.g. 100, 200 or 400")
        name = name or segment
        port = PortConfig(name=name, path=path, protocol="xbus", baud=baud, segment=segment,
                          output_rate_hz=rate)
    else:
        if name is None:
            raise ctx.error(f"{where}.name", "missing for a khub port", 'set name, e.g. name = "hub0"')
        raw = table.get("sensors")
        if not isinstance(raw, dict) or not raw:
            raise ctx.error(f"{where}.sensors", "missing or empty",
                            'map hub sensor indices to segments, e.g. sensors = { 0 = "pelvis" }')
        sensors: dict[int, str] = {}
        for key, seg in raw.items():
            try:
                index = int(key)
            except ValueError:
                index = -1
            if not 0 <= index <= MAX_KHUB_SENSOR:
                raise ctx.error(f"{where}.sensors.{key}", "sensor index is not an integer 0..15",
                                "use the hub's sensor index as the key")
            sensors[index] = _segment(ctx, seg, f"{where}.sensors.{key}")
        port = PortConfig(name=name, path=path, protocol="khub", baud=baud, sensors=sensors)
    if not _NAME_RE.match(port.name):
        raise ctx.error(f"{where}.name", f"{port.name!r} is not a plain name",
                        "use only letters, digits, '_', '.' and '-'")
    return port


def _parse_output(ctx: _Ctx, table: Any, base: Path) -> OutputConfig:
    if table is None:
        return OutputConfig()
    if not isinstance(table, dict):
        raise ctx.error("output", "expected a table", "write it as an [output] table")
    ctx.check_keys(table, _OUTPUT_KEYS, "output")
    return OutputConfig(
        csv=_path(ctx, table, "csv", "output", base),
        mot=_path(ctx, table, "mot", "output", base),
        capture=_path(ctx, table, "capture", "output", base),
        rate_hz=_positive(ctx, table, "rate_hz", "output", None, integer=False),
    )


def _parse_estimator(ctx: _Ctx, table: Any, base: Path) -> EstimatorConfig:
    if table is None:
        return EstimatorConfig(state_dir=base / "state")
    if not isinstance(table, dict):
        raise ctx.error("estimator", "expected a table", "write it as an [estimator] table")
    ctx.check_keys(table, _ESTIMATOR_KEYS, "estimator")
    return EstimatorConfig(
        lag_s=_positive(ctx, table, "lag_s", "estimator", 4.0, integer=False),
        keyframe_rate_hz=_positive(ctx, table, "keyframe_rate_hz", "estimator", 5.0, integer=False),
        calibration=_path(ctx, table, "calibration", "estimator", base),
        state_dir=_path(ctx, table, "state_dir", "estimator", base) or base / "state",
    )


def load_config(
    path: str | Path, zenoh_validator: Callable[[dict, str], object] | None = None
) -> BoxConfig:
    """Read and validate a box configuration file.

    Args:
        path: the TOML file.
        zenoh_validator: optional hook called as ``zenoh_validator(table, box_id)`` with a copy of
            the ``[zenoh]`` table; it raises :class:`ConfigError` if the table is invalid, e.g.
            ``kinestream.zenoh_io.ZenohSettings.from_table``. Its return value is ignored.

    Returns:
        The :class:`BoxConfig`. Port paths are not resolved or opened.

    Raises:
        ConfigError: unreadable file, TOML syntax error (with line and column), or any rule of the
            module docstring broken; one line naming the file, the key and the fix.
    """
    path = Path(path)
    ctx = _Ctx(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file; check the path "
                          "(an example is deploy/example.toml)") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory; give the path of a .toml file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror}); check its permissions") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}); save the file as UTF-8") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: TOML syntax error: {exc}; fix the file at that line") from None
    base = path.resolve().parent
    ctx.check_keys(raw, _TOP_KEYS, "")

    box_id = raw.get("box_id")
    if not isinstance(box_id, str) or not _NAME_RE.match(box_id):
        raise ctx.error("box_id", "missing or not a plain name" if box_id is None else
                        f"{box_id!r} is not a plain name",
                        'set box_id = "box01" (letters, digits, _ . -)')

    ports_raw = raw.get("ports")
    if not isinstance(ports_raw, list) or not ports_raw:
        raise ctx.error("ports", "no ports configured", "add at least one [[ports]] table")
    ports = [_parse_port(ctx, i, t) for i, t in enumerate(ports_raw)]

    seen_path: dict[str, int] = {}
    seen_name: dict[str, int] = {}
    seen_segment: dict[str, str] = {}
    for i, port in enumerate(ports):
        if port.path in seen_path:
            other = seen_path[port.path]
            raise ctx.error(f"ports[{i}].path", f"{port.path} is already used by ports[{other}]",
                            "give each port its own device path")
        seen_path[port.path] = i
        for seg in port.segments:
            if seg in seen_segment:
                raise ctx.error(f"ports[{i}]", f"segment {seg!r} is already served by {seen_segment[seg]}",
                                "each segment has exactly one IMU; remove or rename one")
            seen_segment[seg] = f"ports[{i}] ({port.name})"
        if port.name in seen_name:
            other = seen_name[port.name]
            raise ctx.error(f"ports[{i}].name", f"{port.name!r} is already used by ports[{other}]",
                            "give each port its own name")
        seen_name[port.name] = i

    if "pelvis" not in seen_segment:
        raise ctx.error("ports", "no IMU on the pelvis",
                        "the pelvis IMU is required (its clock is the output time base); configure it")
    missing = [s for s in SEGMENTS if s not in seen_segment]
    if missing:
        log.warning("%s: no IMU configured for %s; the joints that need them will be NaN",
                    path, ", ".join(missing))

    zenoh = raw.get("zenoh", {})
    if not isinstance(zenoh, dict):
        raise ctx.error("zenoh", "expected a table", "write it as a [zenoh] table")
    if zenoh_validator is not None:
        zenoh_validator(_deep_copy(zenoh), box_id)

    return BoxConfig(
        box_id=box_id,
        ports=ports,
        output=_parse_output(ctx, raw.get("output"), base),
        zenoh=zenoh,
        estimator=_parse_estimator(ctx, raw.get("estimator"), base),
        source=path,
    )
