"""Zenoh I/O: the box's public key space, its payloads, and a non-blocking publisher.

Key space (``P`` = configurable prefix, default ``kinestream``; ``B`` = box id), documented with
example payloads in ``docs/zenoh.md``:

=====================================  ==========================================================
``P/B/angles``                         refined angles, one JSON message per output step
``P/B/angles/live``                    low-latency (live) angles, JSON
``P/B/angles/packed``                  refined angles, compact binary (only if ``binary_angles``)
``P/B/angles/live/packed``             live angles, compact binary (only if ``binary_angles``)
``P/B/imu/<segment>/status``           per-IMU rate, error count, connected flag
``P/B/health``                         health snapshot (the pipeline sends one per second)
``P/B/calibration``                    the calibration document, each time it changes
``P/B/alive``                          liveliness token, present while the box runs
``P/B/state/<name>``                   queryable: ``angles``, ``angles/live``, ``health``, ``imu``,
                                       ``calibration``, ``config``, ``conventions``
=====================================  ==========================================================

Angles are in degrees and follow ``conventions.md`` (names, signs, NaN -> ``null``); ``time_s`` is
the output time base (pelvis IMU clock, s). ``utc`` is wall-clock time, ISO 8601 with a ``Z``.

Threading: every ``publish_*``/``set_*`` method only appends to a bounded queue (angles) or replaces
a "latest value" slot (status, health, calibration) and returns; one worker thread serialises and
puts with ``CongestionControl.DROP``, so a slow or absent subscriber never blocks the caller.
Zenoh sessions are not fork-safe and must be closed (an open session with Python callbacks hangs
interpreter exit): :class:`BoxPublisher` is a context manager, and its queryable runs on the Zenoh
network thread (no extra Python thread to join at exit).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import datetime as _dt
import enum
import json
import logging
import math
import re
import struct
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import PurePath
from typing import Any

import numpy as np
import zenoh

from kinestream.conventions import ANGLE_COLUMNS, JOINTS, SEGMENTS, conventions_description, joint_slice
from kinestream.errors import ConfigError, KinestreamError
from kinestream.health import SCHEMA_HEALTH
from kinestream.records import CalibrationState, JointAngles

log = logging.getLogger(__name__)

SCHEMA_ANGLES = "kinestream-angles/1"
SCHEMA_ANGLES_PACKED = "kinestream-angles-packed/1"
SCHEMA_IMU_STATUS = "kinestream-imu-status/1"
SCHEMA_CALIBRATION = "kinestream-calibration/1"
SCHEMA_CONFIG = "kinestream-config/1"
SCHEMA_IMU_STATES = "kinestream-imu-states/1"

#: Payload schema per key suffix, also sent in the conventions reply.
PAYLOAD_SCHEMAS: dict[str, str] = {
    "angles": SCHEMA_ANGLES,
    "angles/live": SCHEMA_ANGLES,
    "angles/packed": SCHEMA_ANGLES_PACKED,
    "angles/live/packed": SCHEMA_ANGLES_PACKED,
    "imu/<segment>/status": SCHEMA_IMU_STATUS,
    "health": SCHEMA_HEALTH,
    "calibration": SCHEMA_CALIBRATION,
    "state/imu": SCHEMA_IMU_STATES,
    "state/config": SCHEMA_CONFIG,
    "state/conventions": "kinestream-conventions/1",
}

#: Names answered by the queryable under ``P/B/state/``.
STATE_NAMES: tuple[str, ...] = (
    "angles", "angles/live", "health", "imu", "calibration", "config", "conventions",
)

MODES = ("router", "peer", "client")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_CHUNK_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")
_ENDPOINT_RE = re.compile(r"^([a-z][a-z0-9\-]*)/(\S+)$")

_JSON = zenoh.Encoding.APPLICATION_JSON
_OCTETS = zenoh.Encoding.APPLICATION_OCTET_STREAM


class ZenohError(KinestreamError):
    """A Zenoh session could not be opened or a box could not be reached (says where and what to do)."""


class PayloadError(KinestreamError):
    """A received payload is not a valid kinestream message (says which schema and what is wrong)."""


# --------------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------------


def _check_chunks(value: Any, what: str, fix: str) -> str:
    if not isinstance(value, str) or not value or not all(_CHUNK_RE.match(c) for c in value.split("/")):
        raise ConfigError(
            f"{what} = {value!r} is not a valid key: use letters, digits, '_', '.', '-' "
            f"(and '/' between parts), no wildcards; {fix}"
        )
    return value


def check_box_id(box_id: Any) -> str:
    """Return ``box_id`` if it is one valid key chunk (letters, digits, ``_.-``), else ConfigError."""
    if not isinstance(box_id, str) or not _CHUNK_RE.match(box_id or ""):
        raise ConfigError(
            f"box id {box_id!r} cannot be used as a Zenoh key part: use letters, digits, '_', '.', '-' "
            "only (e.g. box_id = \"box1\")"
        )
    return box_id


def _check_endpoints(value: Any, where: str) -> list[str]:
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, list | tuple) or not all(isinstance(v, str) for v in items):
        raise ConfigError(f"{where} must be a list of endpoint strings, e.g. [\"{DEFAULT_ENDPOINT}\"]")
    out = []
    for ep in items:
        m = _ENDPOINT_RE.match(ep.strip())
        if not m or m.group(1) not in _PROTOCOLS:
            raise ConfigError(
                f"{where}: {ep!r} is not a Zenoh endpoint; write PROTOCOL/ADDRESS with PROTOCOL one of "
                f"{', '.join(_PROTOCOLS)}, e.g. \"{DEFAULT_ENDPOINT}\" or \"unixsock-stream//run/ks.sock\""
            )
        out.append(ep.strip())
    return out


@dataclass(frozen=True)
class ZenohSettings:
    """How the box's Zenoh session is opened (the ``[zenoh]`` table of the box configuration).

    Attributes:
        mode: ``"router"`` (default: the box is the hub; UIs/recorders connect as clients, no
            zenohd needed), ``"peer"`` or ``"client"`` (needs ``connect``).
        listen: endpoints to listen on, e.g. ``["tcp/127.0.0.1:7447"]``.
        connect: endpoints to connect to (a router, or peers).
        multicast_scouting: UDP multicast discovery; off by default (it reaches beyond the host).
        prefix: first key part(s), default ``"kinestream"``.
        lease_ms: transport lease, ms: a hung (not crashed) box disappears after about this time.
        binary_angles: also publish the compact binary angle payload under ``.../packed``.
        queue_size: angle messages buffered between the pipeline and the worker; beyond it the
            oldest is dropped and counted.
    """

    mode: str = "router"
    listen: list[str] = field(default_factory=lambda: [DEFAULT_ENDPOINT])
    connect: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    prefix: str = "kinestream"
    lease_ms: int = 3000
    binary_angles: bool = False
    queue_size: int = 1024

    _KEYS = ("mode", "listen", "connect", "multicast_scouting", "prefix", "lease_ms", "binary_angles",
             "queue_size")

    @classmethod
    def from_table(cls, table: Mapping[str, Any] | None, box_id: str) -> ZenohSettings:
        """Validate the ``[zenoh]`` table of a box configuration.

        Args:
            table: the parsed ``[zenoh]`` table (``None`` or empty -> all defaults).
            box_id: the box id (validated here, since it becomes a key part).

        Raises:
            ConfigError: naming the key (``zenoh.<key>``) and how to fix it.
        """
        check_box_id(box_id)
        table = dict(table or {})
        unknown = sorted(set(table) - set(cls._KEYS))
        if unknown:
            raise ConfigError(
                f"[zenoh] of box {box_id!r}: unknown key(s) {', '.join(unknown)}; "
                f"valid keys are {', '.join(cls._KEYS)}"
            )
        kw: dict[str, Any] = {}
        mode = table.get("mode", "router")
        if mode not in MODES:
            raise ConfigError(f"zenoh.mode = {mode!r} is not valid; use one of {', '.join(MODES)}")
        kw["mode"] = mode
        if "listen" in table:
            kw["listen"] = _check_endpoints(table["listen"], "zenoh.listen")
        elif mode == "client":
            kw["listen"] = []
        kw["connect"] = _check_endpoints(table.get("connect", []), "zenoh.connect")
        for key in ("multicast_scouting", "binary_angles"):
            if key in table:
                if not isinstance(table[key], bool):
                    raise ConfigError(f"zenoh.{key} = {table[key]!r} must be true or false")
                kw[key] = table[key]
        if "prefix" in table:
            kw["prefix"] = _check_chunks(table["prefix"], "zenoh.prefix", 'e.g. prefix = "kinestream"')
        for key, lo, hi in (("lease_ms", 500, 600_000), ("queue_size", 16, 1_000_000)):
            if key in table:
                v = table[key]
                if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                    raise ConfigError(f"zenoh.{key} = {v!r} must be an integer between {lo} and {hi}")
                kw[key] = v
        settings = cls(**kw)
        settings._check_wiring("zenoh.connect")
        return settings

    def _check_wiring(self, where: str) -> None:
        if self.mode == "client" and not self.connect:
            raise ConfigError(
                f"{where}: mode \"client\" needs at least one router endpoint to connect to, "
                f"e.g. connect = [\"{DEFAULT_ENDPOINT}\"] (or --zenoh-connect {DEFAULT_ENDPOINT})"
            )

    def with_overrides(self, listen: Iterable[str] | None = None,
                       connect: Iterable[str] | None = None) -> ZenohSettings:
        """Replace the configured endpoints (``--zenoh-listen`` / ``--zenoh-connect``); None keeps them."""
        kw: dict[str, Any] = {}
        if listen is not None:
            kw["listen"] = _check_endpoints(list(listen), "--zenoh-listen")
        if connect is not None:
            kw["connect"] = _check_endpoints(list(connect), "--zenoh-connect")
        settings = dataclasses.replace(self, **kw)
        settings._check_wiring("--zenoh-connect")
        return settings

    def as_dict(self) -> dict:
        """Plain JSON-able view (used in the ``state/config`` reply)."""
        return {k: (list(v) if isinstance(v, list) else v) for k, v in dataclasses.asdict(self).items()}

    def to_zenoh_config(self) -> zenoh.Config:
        """A complete ``zenoh.Config``: mode, endpoints, lease, scouting delay 0, multicast as set.

        Never Zenoh's default configuration: that has multicast scouting on and listens on all
        interfaces.
        """
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        c.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        c.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        c.insert_json5("scouting/multicast/enabled", json.dumps(bool(self.multicast_scouting)))
        c.insert_json5("scouting/delay", "0")
        c.insert_json5("transport/link/tx/lease", json.dumps(int(self.lease_ms)))
        return c


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a Zenoh session from settings; ZenohError (not ZError) with a fix when it fails."""
    zenoh.init_log_from_env_or("error")
    try:
        return zenoh.open(settings.to_zenoh_config())
    except zenoh.ZError as exc:
        raise ZenohError(
            f"cannot open the Zenoh session (mode {settings.mode}, listen {settings.listen}, "
            f"connect {settings.connect}): {str(exc).split(' at /')[0]}; check that no other process "
            "uses the listen endpoint and that the connect endpoints are reachable, or override them "
            "with --zenoh-listen / --zenoh-connect"
        ) from None


def open_client(connect: list[str], lease_ms: int = 3000) -> zenoh.Session:
    """Open a ``client`` session (multicast off) to a box or router, for monitors and examples.

    Args:
        connect: endpoints of the box (router mode) or a router, e.g. ``["tcp/127.0.0.1:7447"]``.
        lease_ms: transport lease, ms.

    Raises:
        ZenohError: nothing answers on any endpoint (the message names them).
    """
    settings = ZenohSettings(mode="client", listen=[], connect=_check_endpoints(list(connect), "--connect"),
                             lease_ms=lease_ms)
    settings._check_wiring("--connect")
    zenoh.init_log_from_env_or("error")
    try:
        return zenoh.open(settings.to_zenoh_config())
    except zenoh.ZError:
        raise ZenohError(
            f"no Zenoh router or box answers at {', '.join(settings.connect)}: is the box running "
            "(systemctl status kinestream) and is the endpoint right? Use --connect ENDPOINT"
        ) from None


# --------------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BoxKeys:
    """The key expressions of one box (``prefix``/``box``/...)."""

    prefix: str
    box: str

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.box}"

    @property
    def angles(self) -> str:
        return f"{self.base}/angles"

    @property
    def angles_live(self) -> str:
        return f"{self.base}/angles/live"

    def angles_for(self, stage: str, packed: bool = False) -> str:
        """Key of a stage's angles (``refined`` or ``live``), JSON or packed."""
        key = self.angles if stage == "refined" else self.angles_live
        return key + "/packed" if packed else key

    def imu_status(self, segment: str) -> str:
        return f"{self.base}/imu/{segment}/status"

    @property
    def health(self) -> str:
        return f"{self.base}/health"

    @property
    def calibration(self) -> str:
        return f"{self.base}/calibration"

    @property
    def alive(self) -> str:
        return f"{self.base}/alive"

    def state(self, name: str) -> str:
        return f"{self.base}/state/{name}"


def box_of_key(key: str, prefix: str = "kinestream") -> str | None:
    """The box id in a key such as ``kinestream/box1/alive`` (None if the key is not ours)."""
    head = prefix.rstrip("/") + "/"
    key = str(key)
    if not key.startswith(head):
        return None
    rest = key[len(head):].split("/", 1)
    return rest[0] or None


# --------------------------------------------------------------------------------------------------
# Payloads
# --------------------------------------------------------------------------------------------------


def utc_iso(epoch_s: float) -> str:
    """UTC ISO 8601 text with milliseconds and ``Z``, e.g. ``2026-12-14T19:10:00.123Z``."""
    ms = int(round(epoch_s * 1000.0))
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(ms // 1000)) + f".{ms % 1000:03d}Z"


def parse_utc(text: str) -> float:
    """Epoch seconds from :func:`utc_iso` text (PayloadError if malformed)."""
    try:
        return _dt.datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()
    except (AttributeError, TypeError, ValueError):
        raise PayloadError(
            f"utc = {text!r} is not an ISO 8601 time such as 2026-12-14T19:10:00.123Z"
        ) from None


def jsonable(obj: Any) -> Any:
    """Turn numpy values, enums, paths and non-finite floats (-> None) into plain JSON values."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, enum.Enum):
        return jsonable(obj.value)
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, PurePath):
        return str(obj)
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return jsonable(dataclasses.asdict(obj))
    return str(obj)


def dumps(doc: Any) -> bytes:
    """Compact UTF-8 JSON of :func:`jsonable` (doc) (never emits NaN/Infinity)."""
    return json.dumps(jsonable(doc), separators=(",", ":"), allow_nan=False).encode()


def _round(x: float, nd: int = 3) -> float | None:
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def _rounded_list(x: np.ndarray, nd: int = 3) -> list[float | None]:
    isfinite = math.isfinite
    return [round(f, nd) if isfinite(f) else None for f in np.asarray(x, dtype=float).tolist()]


_JOINT_SLICES = tuple((j.key, joint_slice(j)) for j in JOINTS)


def angles_payload(a: JointAngles, box: str, seq: int, utc_epoch_s: float) -> dict:
    """The ``kinestream-angles/1`` JSON document of one output step.

    Angles and std are degrees rounded to 0.001; NaN becomes ``null``. ``quality`` has one entry
    per joint (``hip_r``...) with the three DOFs' one-sigma std (deg) and observability flags,
    in the joint's DOF order (flexion-like, adduction-like, rotation).
    """
    ang = _rounded_list(a.angles_deg)
    std = _rounded_list(a.std_deg)
    obs = np.asarray(a.observable, dtype=bool).tolist()
    return {
        "schema": SCHEMA_ANGLES,
        "box": box,
        "stage": a.stage,
        "seq": int(seq),
        "time_s": _round(a.t_s, 6),
        "utc": utc_iso(utc_epoch_s),
        "angles_deg": dict(zip(ANGLE_COLUMNS, ang, strict=True)),
        "quality": {k: {"std_deg": std[sl], "observable": obs[sl]} for k, sl in _JOINT_SLICES},
        "calibration": CalibrationState(a.calibration).value,
    }


def _dumps_plain(doc: dict) -> bytes:
    """JSON of a document that already holds only plain values (the angle payloads)."""
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()


# Packed layout, little-endian: magic "KSA1", u8 stage, u8 calibration, u16 reserved, u32 seq,
# f64 time_s, f64 utc epoch s, 18 f32 angles (deg, NaN = missing), 18 f32 std (deg), u32 observable bits.
_PACK = struct.Struct("<4sBBHIdd18f18fI")
_MAGIC = b"KSA1"
_STAGES = ("refined", "live")
_CALIB = tuple(s.value for s in CalibrationState)
PACKED_SIZE = _PACK.size
_BIT_WEIGHTS = 1 << np.arange(18, dtype=np.int64)


def pack_angles(a: JointAngles, seq: int, utc_epoch_s: float) -> bytes:
    """The compact ``kinestream-angles-packed/1`` payload (176 bytes, see docs/zenoh.md)."""
    obs = np.asarray(a.observable, dtype=bool)
    bits = int(np.dot(obs.astype(np.int64), _BIT_WEIGHTS))
    return _PACK.pack(
        _MAGIC, _STAGES.index(a.stage) if a.stage in _STAGES else 0,
        _CALIB.index(CalibrationState(a.calibration)),
        0, int(seq) & 0xFFFFFFFF, float(a.t_s), float(utc_epoch_s),
        *np.asarray(a.angles_deg, dtype=float), *np.asarray(a.std_deg, dtype=float), bits,
    )


def unpack_angles(data: bytes, box: str | None = None) -> dict:
    """Decode a packed payload into the same dict shape as the JSON payload (values unrounded)."""
    data = bytes(data)
    if len(data) != _PACK.size or data[:4] != _MAGIC:
        raise PayloadError(
            f"not a {SCHEMA_ANGLES_PACKED} payload ({len(data)} bytes, "
            f"expected {_PACK.size} starting with KSA1)"
        )
    f = _PACK.unpack(data)
    stage, calib, seq, t_s, utc = f[1], f[2], f[4], f[5], f[6]
    if stage >= len(_STAGES) or calib >= len(_CALIB):
        raise PayloadError(f"{SCHEMA_ANGLES_PACKED}: stage {stage} or calibration {calib} out of range")
    ang, std, bits = f[7:25], f[25:43], f[43]
    quality = {}
    for j in JOINTS:
        sl = joint_slice(j)
        quality[j.key] = {"std_deg": [_round(v, 6) for v in std[sl]],
                          "observable": [bool(bits >> i & 1) for i in range(sl.start, sl.stop)]}
    return {
        "schema": SCHEMA_ANGLES, "box": box, "stage": _STAGES[stage], "seq": seq, "time_s": t_s,
        "utc": utc_iso(utc), "angles_deg": {c: _round(v, 6) for c, v in zip(ANGLE_COLUMNS, ang, strict=True)},
        "quality": quality, "calibration": _CALIB[calib],
    }


def angles_payload_problems(doc: Any) -> list[str]:
    """What is wrong with a ``kinestream-angles/1`` document (empty list = valid)."""
    if not isinstance(doc, dict):
        return ["payload is not a JSON object"]
    problems = []
    if doc.get("schema") != SCHEMA_ANGLES:
        problems.append(f"schema is {doc.get('schema')!r}, expected {SCHEMA_ANGLES!r}")
    if doc.get("stage") not in _STAGES:
        problems.append(f"stage {doc.get('stage')!r} is not one of {_STAGES}")
    for key, typ in (("box", str), ("utc", str), ("seq", int), ("time_s", float | int | None)):
        if not isinstance(doc.get(key), typ):
            problems.append(f"{key} is missing or has the wrong type")
    if doc.get("calibration") not in _CALIB:
        problems.append(f"calibration {doc.get('calibration')!r} is not one of {_CALIB}")
    ang = doc.get("angles_deg")
    if not isinstance(ang, dict) or list(ang) != list(ANGLE_COLUMNS):
        problems.append("angles_deg must have the 18 angle columns in conventions order")
    elif not all(v is None or isinstance(v, float | int) for v in ang.values()):
        problems.append("angles_deg values must be numbers or null")
    q = doc.get("quality")
    if not isinstance(q, dict) or sorted(q) != sorted(j.key for j in JOINTS):
        problems.append("quality must have one entry per joint (hip_r ... ankle_l)")
    else:
        for k, v in q.items():
            if (not isinstance(v, dict) or len(v.get("std_deg", ())) != 3 or len(v.get("observable", ())) != 3
                    or not all(isinstance(b, bool) for b in v["observable"])):
                problems.append(f"quality.{k} needs std_deg[3] and observable[3] (booleans)")
    return problems


def decode_angles(data: bytes, box: str | None = None) -> dict:
    """Decode an angles payload, JSON or packed (detected by its first bytes); PayloadError if invalid."""
    data = bytes(data)
    if data[:4] == _MAGIC:
        return unpack_angles(data, box)
    try:
        doc = json.loads(data)
    except (UnicodeDecodeError, ValueError) as exc:
        raise PayloadError(f"angles payload is not JSON: {exc}") from None
    problems = angles_payload_problems(doc)
    if problems:
        raise PayloadError(f"invalid {SCHEMA_ANGLES} payload: {'; '.join(problems)}")
    return doc


def angles_array(doc: Mapping[str, Any]) -> np.ndarray:
    """(18,) float degrees in ANGLE_COLUMNS order from a decoded angles payload (null -> NaN)."""
    ang = doc["angles_deg"]
    return np.array([np.nan if ang.get(c) is None else float(ang[c]) for c in ANGLE_COLUMNS])


# --------------------------------------------------------------------------------------------------
# Publisher
# --------------------------------------------------------------------------------------------------


def _without(doc: Mapping[str, Any], keys: tuple[str, ...]) -> dict:
    return {k: v for k, v in doc.items() if k not in keys}


@dataclass(frozen=True, slots=True)
class PublisherStats:
    """Counters of a :class:`BoxPublisher` (messages, since open).

    ``published``: puts handed to Zenoh; ``dropped``: angle messages discarded because the queue
    was full; ``superseded``: status/health/calibration values replaced by a newer one before they
    were sent; ``skipped``: messages not serialised because no subscriber matched; ``errors``:
    serialisation or put failures; ``queue_depth`` / ``queue_capacity``: angle queue now.
    """

    published: int = 0
    dropped: int = 0
    superseded: int = 0
    skipped: int = 0
    errors: int = 0
    queue_depth: int = 0
    queue_capacity: int = 0


class BoxPublisher:
    """Publishes one box's angles, status and health; holds its liveliness token and queryable.

    Use as a context manager (``with BoxPublisher(settings, "box1") as pub: ...``) from the process
    that runs the pipeline; open it after any fork (Zenoh is not fork-safe). All ``publish_*`` and
    ``set_*`` methods are safe to call from the pipeline thread: they never block on the network.
    Call them from one thread (the pipeline's); the counters are not locked.

    Args:
        settings: how to open the session.
        box_id: the box id (a key part).
        utc_of: optional mapping from output time ``t_s`` (s) to UTC epoch seconds, used for the
            ``utc`` field of angle payloads. Default: the wall clock at the ``publish_angles`` call.
        session: an already open session to use instead of opening one (it is not closed here).
    """

    def __init__(self, settings: ZenohSettings, box_id: str, *,
                 utc_of: Callable[[float], float] | None = None, session: zenoh.Session | None = None):
        self.settings = settings
        self.box_id = check_box_id(box_id)
        self.keys = BoxKeys(settings.prefix, box_id)
        self._utc_of = utc_of
        self._own_session = session is None
        self._session: zenoh.Session | None = session
        self._cap = int(settings.queue_size)
        self._queue: collections.deque = collections.deque(maxlen=self._cap)
        self._slots: dict[str, tuple[str, Any]] = {}
        self._slot_lock = threading.Lock()
        self._state_lock = threading.Lock()
        # wake-up signal for the worker: a lock held while there is nothing to do; releasing it is
        # far cheaper for the caller than threading.Event.set (no condition variable)
        self._wake = threading.Lock()
        self._wake.acquire()
        self._stop = False
        self._worker: threading.Thread | None = None
        self._seq = {"refined": 0, "live": 0}
        # counters written by the caller's thread
        self._dropped = 0
        self._superseded = 0
        self._rejected = 0
        # counters written by the worker
        self._published = 0
        self._skipped = 0
        self._errors = 0
        # latest state for the queryable (written by the worker and set_* callers)
        self._latest_angles: dict[str, tuple[JointAngles, int, float]] = {}
        self._latest_health: bytes | None = None
        self._latest_imu: dict[str, dict] = {}
        self._calibration: dict | None = None
        self._configuration: dict = {}
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._token = None
        self._queryable = None
        self._warned: set[str] = set()

    # ---- lifecycle -----------------------------------------------------------------------------

    def __enter__(self) -> BoxPublisher:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> None:
        """Open the session, declare publishers, liveliness token and queryable, start the worker."""
        if self._session is None:
            self._session = open_session(self.settings)
        s = self._session
        try:
            def pub(key: str, encoding: zenoh.Encoding, schema: str) -> zenoh.Publisher:
                return s.declare_publisher(key, encoding=encoding.with_schema(schema),
                                           congestion_control=zenoh.CongestionControl.DROP)

            for stage in _STAGES:
                self._publishers[self.keys.angles_for(stage)] = pub(self.keys.angles_for(stage), _JSON,
                                                                    SCHEMA_ANGLES)
                if self.settings.binary_angles:
                    k = self.keys.angles_for(stage, packed=True)
                    self._publishers[k] = pub(k, _OCTETS, SCHEMA_ANGLES_PACKED)
            for seg in SEGMENTS:
                self._publishers[self.keys.imu_status(seg)] = pub(self.keys.imu_status(seg), _JSON,
                                                                  SCHEMA_IMU_STATUS)
            self._publishers[self.keys.health] = pub(self.keys.health, _JSON, SCHEMA_HEALTH)
            self._publishers[self.keys.calibration] = pub(self.keys.calibration, _JSON, SCHEMA_CALIBRATION)
            self._queryable = s.declare_queryable(
                self.keys.state("**"), zenoh.handlers.Callback(self._on_query, indirect=False))
            self._token = s.liveliness().declare_token(self.keys.alive)
        except zenoh.ZError as exc:
            self.close()
            raise ZenohError(f"cannot declare the keys of box {self.box_id!r}: {exc}") from None
        self._stop = False
        self._worker = threading.Thread(target=self._run, name=f"zenoh-pub-{self.box_id}", daemon=True)
        self._worker.start()
        log.info("zenoh: box %s publishing under %s (mode %s, listen %s, connect %s)", self.box_id,
                 self.keys.base, self.settings.mode, self.settings.listen, self.settings.connect)

    def close(self, flush_timeout_s: float = 1.0) -> None:
        """Send what is queued (up to ``flush_timeout_s``), withdraw the token, close the session."""
        if self._worker is not None:
            self._stop = True
            self._signal()
            self._worker.join(flush_timeout_s)
            self._worker = None
        for entity in (self._token, self._queryable, *self._publishers.values()):
            if entity is not None:
                with contextlib.suppress(zenoh.ZError):
                    entity.undeclare()
        self._token = self._queryable = None
        self._publishers.clear()
        if self._session is not None and self._own_session:
            self._session.close()
            self._session = None

    # ---- pipeline-facing, non-blocking -----------------------------------------------------------

    @property
    def stats(self) -> PublisherStats:
        """Current counters (see :class:`PublisherStats`)."""
        return PublisherStats(published=self._published, dropped=self._dropped,
                              superseded=self._superseded, skipped=self._skipped,
                              errors=self._errors + self._rejected,
                              queue_depth=len(self._queue), queue_capacity=self._cap)

    def publish_angles(self, a: JointAngles) -> None:
        """Queue one step's angles: ``refined`` -> ``P/B/angles``, ``live`` -> ``P/B/angles/live``."""
        stage = a.stage if a.stage in self._seq else "refined"
        if stage != a.stage:
            self._warn_once(f"stage:{a.stage}", "angles with unknown stage %r sent as refined", a.stage)
        self._seq[stage] += 1
        utc = time.time() if self._utc_of is None else self._utc_of(a.t_s)
        if len(self._queue) >= self._cap:  # the bounded deque discards the oldest on append
            self._dropped += 1
        self._queue.append((stage, a, self._seq[stage], utc))
        self._signal()

    def publish_imu_status(self, segment: str, status: Mapping[str, Any]) -> None:
        """Queue an IMU status (``connected``, ``rate_hz``, ``errors``, ...); newest per segment wins."""
        if segment not in SEGMENTS:
            self._warn_once(f"seg:{segment}", "imu status for unknown segment %r ignored (expected %s)",
                            segment, ", ".join(SEGMENTS))
            self._rejected += 1
            return
        self._put_slot(f"imu:{segment}", ("imu", (segment, dict(status), time.time())))

    def publish_health(self, snapshot: Mapping[str, Any]) -> None:
        """Queue a health snapshot (see :mod:`kinestream.health`); the newest unsent one wins."""
        self._put_slot("health", ("health", (dict(snapshot), time.time())))

    def set_calibration(self, doc: Mapping[str, Any]) -> None:
        """Set the current calibration document: answered on ``state/calibration``, published once."""
        utc = time.time()
        with self._state_lock:
            self._calibration = {"doc": dict(doc), "utc": utc}
        self._put_slot("calibration", ("calibration", None))

    def set_configuration(self, doc: Mapping[str, Any]) -> None:
        """Set the box configuration answered on ``state/config`` (no secrets, please)."""
        with self._state_lock:
            self._configuration = dict(doc)

    # ---- internals -----------------------------------------------------------------------------

    def _warn_once(self, tag: str, msg: str, *args) -> None:
        if tag not in self._warned:
            self._warned.add(tag)
            log.warning(msg, *args)

    def _signal(self) -> None:
        with contextlib.suppress(RuntimeError):  # already released: the worker has a wake-up pending
            self._wake.release()

    def _put_slot(self, name: str, item: tuple[str, Any]) -> None:
        with self._slot_lock:
            if name in self._slots:
                self._superseded += 1
            self._slots[name] = item
        self._signal()

    def _run(self) -> None:
        while True:
            self._wake.acquire(timeout=0.5)
            while self._queue:
                try:
                    self._send_angles(*self._queue.popleft())
                except Exception:  # a bad record must not kill the worker
                    self._errors += 1
                    log.exception("zenoh: could not publish angles")
            with self._slot_lock:
                slots, self._slots = self._slots, {}
            for kind, payload in slots.values():
                try:
                    self._send_slot(kind, payload)
                except Exception:
                    self._errors += 1
                    log.exception("zenoh: could not publish %s", kind)
            if self._stop and not self._queue and not self._slots:
                return

    def _put(self, key: str, payload: bytes) -> None:
        self._publishers[key].put(payload)
        self._published += 1

    def _send_angles(self, stage: str, a: JointAngles, seq: int, utc: float) -> None:
        with self._state_lock:
            self._latest_angles[stage] = (a, seq, utc)
        if self.settings.binary_angles:  # first: it is the cheap, low-latency one
            pkey = self.keys.angles_for(stage, packed=True)
            if self._publishers[pkey].matching_status.matching:
                self._put(pkey, pack_angles(a, seq, utc))
            else:
                self._skipped += 1
        key = self.keys.angles_for(stage)
        if self._publishers[key].matching_status.matching:
            self._put(key, _dumps_plain(angles_payload(a, self.box_id, seq, utc)))
        else:
            self._skipped += 1

    def _imu_doc(self, segment: str, status: dict, utc: float) -> dict:
        return {"schema": SCHEMA_IMU_STATUS, "box": self.box_id, "segment": segment, "utc": utc_iso(utc),
                **_without(status, ("schema", "box", "segment", "utc"))}

    def _health_doc(self, snapshot: dict, utc: float) -> dict:
        st = self.stats
        return {"schema": SCHEMA_HEALTH, "box": self.box_id, "utc": utc_iso(utc),
                **_without(snapshot, ("schema", "box", "utc", "zenoh")),
                "zenoh": {"published": st.published, "dropped": st.dropped, "superseded": st.superseded,
                          "errors": st.errors, "queue_depth": st.queue_depth,
                          "queue_capacity": st.queue_capacity}}

    def _calibration_doc(self) -> dict | None:
        with self._state_lock:
            cal = self._calibration
        if cal is None:
            return None
        return {"schema": SCHEMA_CALIBRATION, "box": self.box_id, "utc": utc_iso(cal["utc"]),
                "calibration": cal["doc"]}

    def _send_slot(self, kind: str, payload: Any) -> None:
        if kind == "imu":
            segment, status, utc = payload
            doc = self._imu_doc(segment, status, utc)
            with self._state_lock:
                self._latest_imu[segment] = doc
            self._put(self.keys.imu_status(segment), dumps(doc))
        elif kind == "health":
            snapshot, utc = payload
            data = dumps(self._health_doc(snapshot, utc))
            with self._state_lock:
                self._latest_health = data
            self._put(self.keys.health, data)
        elif kind == "calibration":
            doc = self._calibration_doc()
            if doc is not None:
                self._put(self.keys.calibration, dumps(doc))

    def _state_reply(self, name: str) -> bytes | None:
        with self._state_lock:
            latest = dict(self._latest_angles)
            health = self._latest_health
            imu = dict(self._latest_imu)
            config = dict(self._configuration)
        if name in ("angles", "angles/live"):
            item = latest.get("refined" if name == "angles" else "live")
            return None if item is None else _dumps_plain(angles_payload(item[0], self.box_id, *item[1:]))
        if name == "health":
            return health
        if name == "imu":
            return dumps({"schema": SCHEMA_IMU_STATES, "box": self.box_id, "utc": utc_iso(time.time()),
                          "imu": imu})
        if name == "calibration":
            doc = self._calibration_doc()
            return None if doc is None else dumps(doc)
        if name == "config":
            return dumps({"schema": SCHEMA_CONFIG, "box": self.box_id, "utc": utc_iso(time.time()),
                          "zenoh": self.settings.as_dict(), "config": config})
        if name == "conventions":
            return dumps({**conventions_description(), "box": self.box_id, "prefix": self.settings.prefix,
                          "payload_schemas": PAYLOAD_SCHEMAS})
        return None

    def _on_query(self, query: zenoh.Query) -> None:
        """Runs on the Zenoh network thread: answer every state name the query's key matches."""
        try:
            asked = query.key_expr
            for name in STATE_NAMES:
                key = self.keys.state(name)
                if zenoh.KeyExpr(key).intersects(asked):
                    data = self._state_reply(name)
                    if data is not None:
                        query.reply(key, data, encoding=_JSON)
        except Exception:  # never let an exception reach the network thread
            log.exception("zenoh: query %s failed", query.selector)
