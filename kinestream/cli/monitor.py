"""``kinestream monitor``: a live terminal view of one box over Zenoh (angles, health, sensors).

The monitor is a Zenoh ``client``: it finds the box by its liveliness token, reads the current
state from the box's queryable, then follows its topics through ring-buffer handlers (no Python
callback threads, and a slow terminal never holds the box back).
"""

from __future__ import annotations

import json
import logging
import time
from typing import Any

import typer
import zenoh
from rich.console import Console, Group
from rich.live import Live
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from kinestream.conventions import DOF_NAMES, SEGMENTS
from kinestream.zenoh_io import (
    DEFAULT_ENDPOINT,
    BoxKeys,
    PayloadError,
    ZenohError,
    box_of_key,
    decode_angles,
    open_client,
)

log = logging.getLogger(__name__)


class BoxNotFoundError(ZenohError):
    """No (or not the requested) box is alive on the router the monitor connected to."""


class MonitorState:
    """Latest values seen from one box; fed with raw Zenoh payloads, rendered by :func:`render`."""

    def __init__(self, box: str, prefix: str = "kinestream"):
        self.keys = BoxKeys(prefix, box)
        self.box = box
        self.angles: dict[str, dict | None] = {"refined": None, "live": None}
        self.angles_rx: dict[str, float] = {}
        self.health: dict | None = None
        self.imu: dict[str, dict] = {}
        self.calibration: dict | None = None
        self.config: dict | None = None
        self.alive = True
        self.offline_since: float | None = None
        self.bad_payloads = 0

    def ingest(self, key: str, data: bytes, now: float | None = None) -> None:
        """Take one message (topic or ``state/...`` reply); malformed payloads are counted, not raised."""
        now = time.monotonic() if now is None else now
        base = self.keys.base + "/"
        rel = str(key)[len(base):] if str(key).startswith(base) else None
        if rel is None:
            return
        if rel.startswith("state/"):
            rel = rel[len("state/"):]
        try:
            if rel in ("angles", "angles/live"):
                doc = decode_angles(data, self.box)
                self.angles[doc["stage"]] = doc
                self.angles_rx[doc["stage"]] = now
                return
            doc = json.loads(bytes(data))
            if not isinstance(doc, dict):
                raise PayloadError(f"{key}: not a JSON object")
            if rel == "health":
                self.health = doc
            elif rel == "imu":
                self.imu.update({k: v for k, v in doc.get("imu", {}).items() if isinstance(v, dict)})
            elif rel.startswith("imu/") and rel.endswith("/status"):
                self.imu[rel.split("/")[1]] = doc
            elif rel == "calibration":
                self.calibration = doc
            elif rel == "config":
                self.config = doc
        except (PayloadError, ValueError, UnicodeDecodeError) as exc:
            self.bad_payloads += 1
            log.debug("ignoring bad payload on %s: %s", key, exc)

    def set_alive(self, alive: bool, now: float | None = None) -> None:
        self.alive = alive
        self.offline_since = None if alive else (time.monotonic() if now is None else now)

    @property
    def calibration_state(self) -> str:
        """Calibration state from the newest source: angles, then health, then the calibration doc."""
        for stage in ("live", "refined"):
            if self.angles[stage]:
                return self.angles[stage]["calibration"]
        if self.health and "calibration" in self.health:
            return str(self.health["calibration"])
        cal = (self.calibration or {}).get("calibration")
        if isinstance(cal, dict) and "state" in cal:
            return str(cal["state"])
        return "unknown"


def _fmt(v: Any, nd: int = 1) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float | int):
        return f"{v:.{nd}f}"
    return str(v)


def _angles_table(state: MonitorState) -> Table:
    t = Table(title="joint angles (deg)  * = weakly observable", expand=False)
    t.add_column("angle")
    for side in ("right", "left"):
        t.add_column(f"{side} live", justify="right")
        t.add_column(f"{side} refined", justify="right")
        t.add_column("±1σ", justify="right")
    for joint in ("hip", "knee", "ankle"):
        for i, dof in enumerate(DOF_NAMES[joint]):
            row = [f"{joint} {dof}"]
            for side in ("r", "l"):
                col = f"{joint}_{dof}_{side}"
                for stage in ("live", "refined"):
                    doc = state.angles[stage]
                    if doc is None:
                        row.append("—")
                        continue
                    q = doc["quality"][f"{joint}_{side}"]
                    mark = "" if q["observable"][i] else "*"
                    row.append(_fmt(doc["angles_deg"].get(col)) + mark)
                ref = state.angles["refined"] or state.angles["live"]
                row.append(_fmt(ref["quality"][f"{joint}_{side}"]["std_deg"][i]) if ref else "—")
            t.add_row(*row)
    return t


def _health_table(state: MonitorState) -> Table:
    t = Table(title="pipeline", expand=False)
    for c in ("stage", "rate Hz", "queue", "latency ms", "dropped"):
        t.add_column(c, justify="left" if c == "stage" else "right")
    h = state.health or {}
    for name, st in (h.get("stages") or {}).items():
        if not isinstance(st, dict):
            continue
        cap = st.get("queue_capacity")
        queue = f"{_fmt(st.get('queue_depth'), 0)}" + (f"/{cap}" if cap else "")
        t.add_row(name, _fmt(st.get("rate_hz")), queue, _fmt(st.get("latency_ms")),
                  _fmt(st.get("dropped"), 0))
    z = h.get("zenoh")
    if isinstance(z, dict):
        queue = f"{_fmt(z.get('queue_depth'), 0)}/{_fmt(z.get('queue_capacity'), 0)}"
        t.add_row("zenoh", _fmt(z.get("published"), 0) + " sent", queue, "—", _fmt(z.get("dropped"), 0))
    return t


def _sensor_table(state: MonitorState) -> Table:
    t = Table(title="sensors", expand=False)
    for c in ("segment", "connected", "rate Hz", "errors"):
        t.add_column(c, justify="left" if c == "segment" else "right")
    sensors = dict((state.health or {}).get("sensors") or {})
    sensors.update(state.imu)
    for seg in SEGMENTS:
        s = sensors.get(seg)
        if s is None:
            t.add_row(seg, "—", "—", "—")
        else:
            t.add_row(seg, _fmt(s.get("connected")), _fmt(s.get("rate_hz")), _fmt(s.get("errors"), 0))
    return t


def render(state: MonitorState, endpoint: str, now: float | None = None) -> Group:
    """The whole screen for one refresh."""
    now = time.monotonic() if now is None else now
    h = state.health or {}
    status = "ALIVE" if state.alive else f"OFFLINE for {now - (state.offline_since or now):.0f} s"
    head = Text.assemble(
        (f"box {state.box}", "bold"), f" @ {endpoint}   ", (status, "green" if state.alive else "bold red"),
        f"   calibration: {state.calibration_state}",
        f"   uptime: {_fmt(h.get('uptime_s'), 0)} s" if h else "",
    )
    ref = state.angles["refined"] or state.angles["live"]
    if ref:
        stage = "refined" if state.angles["refined"] else "live"
        age = now - state.angles_rx.get(stage, now)
        head.append(f"\nangles t = {ref['time_s']:.2f} s   utc {ref['utc']}   received {age:.1f} s ago")
    else:
        head.append("\nno angles yet (the box publishes them once calibration is at least provisional)")
    lat = h.get("latency_ms") or {}
    drop = h.get("dropped") or {}
    extra = []
    if lat:
        extra.append("latency ms: " + ", ".join(f"{k} {_fmt(v)}" for k, v in lat.items()))
    if drop:
        extra.append("dropped: " + ", ".join(f"{k} {v}" for k, v in drop.items()))
    if state.bad_payloads:
        extra.append(f"malformed messages ignored: {state.bad_payloads}")
    parts: list[Any] = [Panel(head, title="kinestream monitor"), _angles_table(state)]
    side = Table.grid(padding=(0, 2))
    side.add_row(_health_table(state), _sensor_table(state))
    parts.append(side)
    if extra:
        parts.append(Text("\n".join(extra)))
    return Group(*parts)


def find_boxes(session: zenoh.Session, prefix: str, timeout_s: float) -> list[str]:
    """Box ids whose liveliness token ``<prefix>/<box>/alive`` is present now."""
    boxes = set()
    for r in session.liveliness().get(f"{prefix}/*/alive", timeout=timeout_s):
        if r.ok is not None:
            b = box_of_key(str(r.ok.key_expr), prefix)
            if b:
                boxes.add(b)
    return sorted(boxes)


def _choose_box(session: zenoh.Session, prefix: str, box: str | None, endpoint: str, timeout_s: float) -> str:
    alive = find_boxes(session, prefix, timeout_s)
    listing = ", ".join(alive) if alive else "none"
    if box is not None:
        if box not in alive:
            raise BoxNotFoundError(
                f"box {box!r} not found at {endpoint} under prefix {prefix!r} (alive boxes: {listing}); "
                "check --box, --connect and --prefix, and that the box is running"
            )
        return box
    if len(alive) == 1:
        return alive[0]
    if not alive:
        raise BoxNotFoundError(
            f"no kinestream box found at {endpoint} under prefix {prefix!r}; is the box running "
            "(systemctl status kinestream)? Check --connect and --prefix"
        )
    raise BoxNotFoundError(f"several boxes are alive at {endpoint} ({listing}); choose one with --box")


def run_monitor(connect: str, box: str | None, prefix: str = "kinestream", duration_s: float = 0.0,
                once: bool = False, timeout_s: float = 2.0, console: Console | None = None) -> int:
    """Find the box, then show it once (``once``) or live for ``duration_s`` (0 = until Ctrl-C)."""
    console = console or Console(width=None if Console().is_terminal else 120)
    session = open_client([connect])
    try:
        box = _choose_box(session, prefix, box, connect, timeout_s)
        state = MonitorState(box, prefix)
        k = state.keys
        ring = zenoh.handlers.RingChannel
        subs = [session.declare_subscriber(key, ring(n)) for key, n in (
            (k.angles, 4), (k.angles_live, 4), (k.health, 4), (f"{k.base}/imu/*/status", 64),
            (k.calibration, 4))]
        alive = session.liveliness().declare_subscriber(k.alive, zenoh.handlers.FifoChannel(64))
        for r in session.get(k.state("**"), timeout=timeout_s):
            if r.ok is not None:
                state.ingest(str(r.ok.key_expr), r.ok.payload.to_bytes())

        def poll() -> None:
            for sub in subs:
                while (s := sub.try_recv()) is not None:
                    state.ingest(str(s.key_expr), s.payload.to_bytes())
            while (ev := alive.try_recv()) is not None:
                state.set_alive(ev.kind == zenoh.SampleKind.PUT)

        if once:
            deadline = time.monotonic() + timeout_s
            while not any(state.angles.values()) and time.monotonic() < deadline:
                time.sleep(0.05)
                poll()
            poll()
            console.print(render(state, connect))
            return 0
        end = time.monotonic() + duration_s if duration_s > 0 else float("inf")
        try:
            with Live(render(state, connect), console=console, refresh_per_second=4) as live:
                while time.monotonic() < end:
                    time.sleep(0.2)
                    poll()
                    live.update(render(state, connect))
        except KeyboardInterrupt:
            pass
        return 0
    finally:
        session.close()


def register(app: typer.Typer) -> None:
    @app.command()
    def monitor(
        connect: str = typer.Option(DEFAULT_ENDPOINT, "--connect", help="Zenoh endpoint of the box/router."),
        box: str = typer.Option(None, "--box", help="Box id (default: the only box alive)."),
        prefix: str = typer.Option("kinestream", "--prefix", help="Zenoh key prefix of the box."),
        duration: float = typer.Option(0.0, "--duration", help="Stop after this many seconds (0 = Ctrl-C)."),
        once: bool = typer.Option(False, "--once", help="Print one frame and exit (non-interactive)."),
        timeout: float = typer.Option(2.0, "--timeout", help="Seconds to wait for the box to answer."),
    ) -> None:
        """Live view of a box: angles, pipeline health, sensors, calibration state.

        Example: kinestream monitor --connect tcp/192.168.1.20:7447 --box box01
        """
        raise typer.Exit(run_monitor(connect, box, prefix, duration, once, timeout))
