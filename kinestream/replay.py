"""Replay a ``.kcap`` capture through pseudo-terminals, as if the devices were plugged in.

Every port of the capture becomes a pty whose slave is reachable through a stable symlink
``DIR/<segment>`` (Xbus ports) or ``DIR/<port name>`` (hub ports, e.g. ``DIR/hub0``; the manifest's
``name`` key, else ``hub<index>``). Point a box configuration (or ``kinestream record``) at those
paths and it reads the capture as live serial data.

Timing (:class:`Pacer`): each port plays its records at the recorded ``host_ns`` intervals divided
by ``speed``. Pacing is a separate wrapper around the record list (like python-can's
``MessageSync``), so the bytes are the same at any speed. Each port has its own clock, started when
that port starts streaming; while a port is not streaming (no reader, configuration mode,
unplugged) its clock keeps running and the records that fall due are skipped, as a real device's
output would be lost. Streaming resumes at a message boundary.

Opening handshake (shared/notes/zenoh-serial.md §4, pitfall (a): pyserial flushes the input when it
opens, so bytes written earlier are lost): the player waits until a reader holds the slave open
(``POLLHUP`` on the master clears) and, for a fresh pty, until the reader has switched the line to
raw mode (``ICANON`` off in the pty's termios), then waits ``settle_s`` more before writing anything.
A byte written by the host is also proof that the reader is ready.

Xbus ports play the device side with :class:`~kinestream.drivers.xbus_device.XbusDeviceEmulator`:
WakeUp once the port is open, answers to the host's configuration, and recorded MTData2 only after
GoToMeasurement, or after ``wakeup_timeout_s`` if the host never talks (then streaming starts once
the port is opened). A GoToConfig during streaming is answered after the current message is
complete, so the answer never lands inside an MTData2 message. Hub ports stream once opened.

End of the capture: without ``loop`` the player keeps its master open until the reader has read
every byte (pitfall (b): closing the master discards unread bytes), then reports ``done``. With
``loop`` it starts again from the first record; the devices' counters then jump backwards (a real
device would wrap instead), which parsers report as a clock jump. Each restart is logged and
counted.

Faults for tests: :class:`Unplug` closes a port (symlink removed, master closed: the reader sees
EIO) for a wall-clock duration and then recreates it (a new pty behind the same symlink; an Xbus
device "powers on" again with WakeUp); :class:`Drop` discards bytes from the stream (a pty applies
back-pressure where a real UART overruns, pitfall (c), so overruns are simulated here).
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import select
import struct
import termios
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from kinestream.capture import CaptureReader
from kinestream.drivers.xbus import XbusParser
from kinestream.drivers.xbus_device import XbusDeviceEmulator
from kinestream.errors import KinestreamError, RecordingError

log = logging.getLogger(__name__)

#: DeviceID reported by the emulator when the manifest holds none: 0x0380_0000 + port index.
EMULATED_DEVICE_ID_BASE = 0x0380_0000
#: A reply waits at most this many records for the current message to end.
_MAX_ALIGN_RECORDS = 64
#: A reader that opens a fresh pty without making it raw is served anyway after this, s.
COOKED_GRACE_S = 1.0
#: Reading a capture for a time range stops this long after the range's end, ns.
_READ_MARGIN_NS = 2_000_000_000


class ReplayError(KinestreamError):
    """The replay cannot be set up (pty folder, capture content)."""


@dataclass(frozen=True)
class Unplug:
    """Unplug a port for a while.

    Attributes:
        port: port name (segment / hub name) or index.
        at_s: when, in seconds of that port's recording time after its stream started.
        duration_s: how long it stays unplugged, wall-clock seconds (the reader's reconnect logic
            runs on real time).
    """

    port: str | int
    at_s: float
    duration_s: float


@dataclass(frozen=True)
class Drop:
    """Discard bytes from a port's stream.

    Attributes:
        port: port name or index.
        at_s: recording time (s after that port's stream started) of the first dropped byte.
        nbytes: number of bytes discarded.
    """

    port: str | int
    at_s: float
    nbytes: int


@dataclass(frozen=True)
class ReplayPortStatus:
    """State of one replayed port (a snapshot).

    Attributes:
        index, name, protocol: which port.
        link: the symlink readers open.
        state: ``waiting`` (no reader yet), ``config`` (Xbus, not measuring), ``streaming``,
            ``unplugged``, ``draining`` or ``done``.
        records_sent, bytes_sent: recorded data written to the pty.
        records_skipped: records that fell due while the port was not streaming.
        bytes_dropped: bytes discarded by :class:`Drop` faults or while no reader was open.
        loops: restarts from the first record (``loop`` mode).
        unplugs: :class:`Unplug` faults played.
        host_bytes: bytes the reader wrote to the port (the host's side of the conversation).
        opens: reader opens detected.
    """

    index: int
    name: str
    protocol: str
    link: Path
    state: str = "waiting"
    records_sent: int = 0
    bytes_sent: int = 0
    records_skipped: int = 0
    bytes_dropped: int = 0
    loops: int = 0
    unplugs: int = 0
    host_bytes: int = 0
    opens: int = 0


class Pacer:
    """Pacing of one port's records: which records are due at a given time.

    Args:
        rel_ns: record times, ns relative to the port's first record (non-decreasing).
        speed: playback speed factor (2.0 = twice as fast).
        loop: start again after the last record.

    The pacer is started with :meth:`start` (monotonic seconds); :meth:`due` then tells whether the
    record at :attr:`index` is due. :meth:`advance` moves to the next record (wrapping in loop mode,
    which shifts the origin by the capture length plus one mean record interval).
    """

    def __init__(self, rel_ns: Sequence[int], speed: float = 1.0, loop: bool = False) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed}")
        self.rel_s = [t * 1e-9 for t in rel_ns]
        self.speed = float(speed)
        self.loop = loop
        self.index = 0
        self.loops = 0
        self.t0: float | None = None
        n = len(self.rel_s)
        step = (self.rel_s[-1] - self.rel_s[0]) / (n - 1) if n > 1 else 0.01
        self.period_s = (self.rel_s[-1] if n else 0.0) + step

    @property
    def started(self) -> bool:
        return self.t0 is not None

    @property
    def finished(self) -> bool:
        return self.index >= len(self.rel_s)

    def start(self, now: float) -> None:
        self.t0 = now - self.rel_s[self.index] / self.speed if not self.finished else now

    def clock_s(self, now: float) -> float:
        """Recording time (s since the port's first record, loops included) at ``now``."""
        return 0.0 if self.t0 is None else (now - self.t0) * self.speed

    def due_at(self) -> float:
        """Monotonic time when the current record is due."""
        return self.t0 + (self.rel_s[self.index] + self.loops * self.period_s) / self.speed

    def due(self, now: float) -> bool:
        return not self.finished and self.t0 is not None and now >= self.due_at()

    def advance(self) -> None:
        self.index += 1
        if self.finished and self.loop and self.rel_s:
            self.index = 0
            self.loops += 1


def paced(records: Sequence[tuple[int, bytes]], speed: float = 1.0,
          stop: threading.Event | None = None) -> Iterator[tuple[int, bytes]]:
    """Yield ``(rel_ns, data)`` records at their recorded intervals / ``speed`` (sleeping between)."""
    if not records:
        return
    pacer = Pacer([r[0] for r in records], speed)
    pacer.start(time.monotonic())
    while not pacer.finished:
        wait = pacer.due_at() - time.monotonic()
        if wait > 0:
            if stop is not None:
                if stop.wait(wait):
                    return
            else:
                time.sleep(wait)
        yield records[pacer.index]
        pacer.advance()


def _port_name(entry: dict) -> str:
    if entry["protocol"] == "xbus":
        return str(entry["segment"])
    return str(entry.get("name") or f"hub{entry['index']}")


def _boundaries(protocol: str, datas: Sequence[bytes]) -> list[bool]:
    """``aligned[k]``: the stream is at a message boundary after record ``k``."""
    out = []
    if protocol == "xbus":
        parser = XbusParser()
        for d in datas:
            parser.feed(d)
            out.append(parser.pending_bytes == 0)
    else:
        out = [d.endswith(b"\0") for d in datas]
    return out


def _trim_to_message(protocol: str, records: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
    """Drop the leading records of a range that starts inside a message (``start_s`` > 0)."""
    if not records or (protocol == "xbus" and records[0][1][:2] == b"\xfa\xff"):
        return records
    aligned = _boundaries(protocol, [d for _, d in records])
    for k, ok in enumerate(aligned[:-1]):
        if ok:
            t0 = records[k + 1][0]
            return [(t - t0, d) for t, d in records[k + 1:]]
    return records


def _pty_raw(master: int) -> bool:
    try:
        return not termios.tcgetattr(master)[3] & termios.ICANON
    except termios.error:
        return False


def _unread_bytes(slave_path: str) -> int | None:
    """Bytes waiting in the slave's input queue (None if it cannot be asked)."""
    try:
        fd = os.open(slave_path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        buf = bytearray(4)
        fcntl.ioctl(fd, termios.FIONREAD, buf)
        return struct.unpack("i", buf)[0]
    except OSError:
        return None
    finally:
        os.close(fd)


class _PortPlayer:
    """One port: pty, symlink, pacing, device emulation, faults."""

    def __init__(self, replayer: Replayer, entry: dict, records: list[tuple[int, bytes]],
                 unplugs: list[Unplug], drops: list[Drop], trim: bool = False) -> None:
        self.r = replayer
        self.entry = entry
        self.index = int(entry["index"])
        self.name = _port_name(entry)
        self.protocol = entry["protocol"]
        self.link = replayer.pty_dir / self.name
        if trim:
            records = _trim_to_message(self.protocol, records)
        self.datas = [d for _, d in records]
        self.aligned = _boundaries(self.protocol, self.datas)
        self.pacer = Pacer([t for t, _ in records], replayer.speed, replayer.loop)
        self.unplugs = sorted(unplugs, key=lambda u: u.at_s)
        self.drops = sorted(drops, key=lambda d: d.at_s)
        self.drop_left = 0
        self.emulator: XbusDeviceEmulator | None = None
        if self.protocol == "xbus":
            did = entry.get("device_id")
            if isinstance(did, str):
                try:
                    did = int(did, 0)
                except ValueError:
                    did = None
            if not isinstance(did, int):
                did = EMULATED_DEVICE_ID_BASE + self.index
            self.emulator = XbusDeviceEmulator(did, replayer.wakeup_timeout_s, name=self.name)
        self.status = ReplayPortStatus(self.index, self.name, self.protocol, self.link)
        self.master: int | None = None
        self.slave_path = ""
        self.fresh = True  # no reader has configured this pty yet
        self.cooked_since: float | None = None  # a reader opened it but left it in cooked mode
        self.reader_open = False
        self.ready_at: float | None = None  # reader detected; writing allowed from this time
        self.out = bytearray()  # bytes accepted for the reader but not yet written (back-pressure)
        self.mid_message = False  # the last record written ended inside a message
        self.replies = bytearray()  # device answers waiting for a message boundary
        self._pending_wakeup = False  # announce WakeUp once the reader is ready
        self.thread = threading.Thread(target=self._run, name=f"replay-{self.name}", daemon=True)

    # -------------------------------------------------------------- status helpers
    def _set(self, **kw) -> None:
        with self.r._lock:
            self.status = replace(self.status, **kw)

    def _add(self, **kw) -> None:
        with self.r._lock:
            self.status = replace(self.status, **{k: getattr(self.status, k) + v for k, v in kw.items()})

    # -------------------------------------------------------------- pty plumbing
    def plug(self) -> None:
        master, slave = os.openpty()
        self.slave_path = os.ttyname(slave)
        os.close(slave)  # only the reader holds the slave: POLLHUP on the master means "no reader"
        os.set_blocking(master, False)
        self.master = master
        self.fresh = True
        self.cooked_since = None
        self.reader_open = False
        self.ready_at = None
        self.out.clear()
        self.replies.clear()
        self.mid_message = False
        tmp = self.link.with_name(f".{self.link.name}.tmp")
        if self.link.exists() and not self.link.is_symlink():
            os.close(master)
            self.master = None
            raise ReplayError(f"{self.link}: exists and is not a symlink; choose an empty --pty folder")
        try:
            tmp.unlink(missing_ok=True)
            os.symlink(self.slave_path, tmp)
            os.replace(tmp, self.link)
        except OSError as exc:
            raise ReplayError(f"{self.link}: cannot create the pty symlink ({exc.strerror}); "
                              "check that the --pty folder is writable") from None
        log.debug("%s: %s -> %s", self.name, self.link, self.slave_path)

    def unplug(self) -> None:
        with contextlib.suppress(OSError):
            if self.link.is_symlink() and os.readlink(self.link) == self.slave_path:
                self.link.unlink()  # only our own link, never a file that was there before
        if self.master is not None:
            os.close(self.master)
            self.master = None
        self.reader_open = False
        self.ready_at = None
        self.out.clear()
        self.replies.clear()

    # -------------------------------------------------------------- I/O
    def _poll_master(self, timeout_s: float) -> int:
        p = select.poll()
        events = select.POLLIN | (select.POLLOUT if self.out else 0)
        p.register(self.master, events)
        res = p.poll(max(0, int(timeout_s * 1000)))
        return res[0][1] if res else 0

    def _emit(self, data: bytes) -> None:
        """Queue bytes for the reader (dropped when no reader is ready)."""
        if self.ready_at is None or time.monotonic() < self.ready_at:
            self._add(bytes_dropped=len(data))
            return
        self.out += data
        self._flush()

    def _flush(self) -> None:
        while self.out and self.master is not None:
            try:
                n = os.write(self.master, self.out)
            except BlockingIOError:
                return
            except OSError:
                self._add(bytes_dropped=len(self.out))
                self.out.clear()
                return
            del self.out[:n]

    def _host_bytes(self, data: bytes, now: float) -> None:
        self._add(host_bytes=len(data))
        if self.ready_at is None or self.ready_at > now:
            self.ready_at = now  # the host talks: it is open and configured
        if self.emulator is not None:
            if self._pending_wakeup:
                # The host spoke first: the device booted earlier and its WakeUp went unheard.
                self._pending_wakeup = False
                self.emulator.power_on(now)
            self.replies += self.emulator.receive(data, now)

    def _send_replies(self) -> None:
        """Write device answers, completing the current message first."""
        if not self.replies:
            return
        budget = _MAX_ALIGN_RECORDS
        while self.mid_message and budget and not self.pacer.finished:
            self._write_record()
            budget -= 1
        self._emit(bytes(self.replies))
        self.replies.clear()

    def _write_record(self) -> None:
        k = self.pacer.index
        data = self.datas[k]
        clock = self.pacer.clock_s(time.monotonic())
        while self.drops and clock >= self.drops[0].at_s:
            self.drop_left += self.drops.pop(0).nbytes
        if self.drop_left:
            cut = min(self.drop_left, len(data))
            self.drop_left -= cut
            self._add(bytes_dropped=cut)
            data = data[cut:]
        if data:
            self._emit(data)
        self._add(records_sent=1, bytes_sent=len(data))
        self.mid_message = not self.aligned[k]
        before = self.pacer.loops
        self.pacer.advance()
        if self.pacer.loops != before:
            log.warning("%s: end of capture, starting again (loop %d); device counters jump back",
                        self.name, self.pacer.loops)
            self._set(loops=self.pacer.loops)
            self.mid_message = False

    def _skip_due(self, now: float) -> None:
        """Skip records that fell due while not streaming; stop at a message boundary."""
        skipped = 0
        while self.pacer.due(now):
            self.pacer.advance()
            skipped += 1
        # Resume on a message boundary: skip the rest of a message cut by the pause.
        while not self.pacer.finished and self.pacer.index > 0 and not self.aligned[self.pacer.index - 1]:
            self.pacer.advance()
            skipped += 1
        if skipped:
            self._add(records_skipped=skipped)
            self._set(loops=self.pacer.loops)

    # -------------------------------------------------------------- main loop
    def _streaming_allowed(self) -> bool:
        if self.ready_at is None or time.monotonic() < self.ready_at:
            return False
        return self.emulator is None or self.emulator.measuring

    def _check_reader(self, revents: int, now: float) -> None:
        hup = bool(revents & select.POLLHUP)
        if hup and self.reader_open:
            log.info("%s: reader closed the port", self.name)
            self.reader_open = False
            self.ready_at = None
            self._add(bytes_dropped=len(self.out))
            self.out.clear()
            self.mid_message = False
        elif not hup and not self.reader_open:
            if self.fresh and not _pty_raw(self.master):
                # Opened, but not yet switched to raw (pyserial flushes right after doing so).
                if self.cooked_since is None:
                    self.cooked_since = now
                if now - self.cooked_since < COOKED_GRACE_S:
                    return
                log.warning("%s: the reader keeps the line in cooked mode; CR, LF and control bytes "
                            "may be altered (open it with pyserial, or use 'stty raw')", self.name)
            self.cooked_since = None
            self.reader_open = True
            self.fresh = False
            self.ready_at = now + self.r.settle_s
            self._add(opens=1)
            log.info("%s: reader opened %s", self.name, self.link)
            if self.emulator is not None and self.emulator.state == XbusDeviceEmulator.BOOTING:
                self._pending_wakeup = True

    def _run(self) -> None:
        try:
            self._play()
        except Exception as exc:  # noqa: BLE001 - report and end this port, not the process
            log.exception("%s: replay failed", self.name)
            self.r._errors.append(f"{self.name}: {exc}")
        finally:
            self._set(state="done")

    def _play(self) -> None:
        stop = self.r._stop
        self.plug()
        while not stop.is_set():
            now = time.monotonic()
            # Faults: unplug.
            if self.unplugs and self.pacer.started and self.pacer.clock_s(now) >= self.unplugs[0].at_s:
                u = self.unplugs.pop(0)
                log.info("%s: unplugged for %.1f s", self.name, u.duration_s)
                self._set(state="unplugged")
                self._add(unplugs=1)
                self.unplug()
                if stop.wait(u.duration_s):
                    return
                self.plug()
                if self.emulator is not None:
                    self.emulator.state = XbusDeviceEmulator.BOOTING
                self._skip_due(time.monotonic())
                continue
            revents = self._poll_master(0)
            self._check_reader(revents, now)
            if self.reader_open and revents & select.POLLIN:
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    data = b""
                if data:
                    self._host_bytes(data, now)
            if self.out:
                self._flush()
            ready = self.ready_at is not None and now >= self.ready_at
            if self.emulator is not None:
                if ready and self._pending_wakeup:
                    self._pending_wakeup = False
                    self._emit(self.emulator.power_on(now))
                self.emulator.poll(now)
                if ready:
                    self._send_replies()
            streaming = self._streaming_allowed()
            if streaming and not self.pacer.started:
                self.pacer.start(now)
            if self.pacer.finished:
                if self._drain():
                    return
                continue
            if streaming:
                while self.pacer.due(now) and not self.pacer.finished:
                    self._write_record()
                self._set(state="streaming")
            else:
                if self.pacer.started:
                    self._skip_due(now)
                state = "waiting" if not ready else "config"
                self._set(state=state)
            # Sleep until the next due record, a host byte, or 5 ms.
            wait = 0.005
            if streaming and not self.pacer.finished:
                wait = min(wait, max(0.0, self.pacer.due_at() - time.monotonic()))
            if self.master is not None and self.reader_open:
                self._poll_master(wait)
            else:
                stop.wait(wait)  # POLLHUP would make poll() return at once

    def _drain(self) -> bool:
        """After the last record: wait until the reader has read everything; ``True`` when done."""
        self._set(state="draining")
        deadline = time.monotonic() + self.r.drain_timeout_s
        zero = 0
        while not self.r._stop.is_set() and time.monotonic() < deadline:
            self._flush()
            if self._poll_master(0) & select.POLLHUP:
                break  # no reader: nothing more can be delivered
            unread = _unread_bytes(self.slave_path)
            zero = zero + 1 if (unread == 0 and not self.out) else 0
            if zero >= 3 or unread is None:
                break
            self.r._stop.wait(0.02)
        else:
            if not self.r._stop.is_set():
                log.warning("%s: reader did not read the last bytes within %.0f s",
                            self.name, self.r.drain_timeout_s)
        log.info("%s: capture played (%d records)", self.name, self.status.records_sent)
        return True


class Replayer:
    """Replay a capture through ptys (see the module docstring).

    Args:
        capture: the ``.kcap`` file.
        pty_dir: folder for the symlinks (created if missing).
        speed: playback speed factor.
        loop: restart at the end.
        start_s, duration_s: play only records in ``[start_s, start_s + duration_s)`` s after the
            capture's first record (host clock); with ``start_s`` > 0 each port starts at its
            first whole message.
        unplug, drop: faults, see :class:`Unplug` and :class:`Drop`.
        wakeup_timeout_s: an Xbus device whose WakeUp the host ignores streams after this, s.
        settle_s: wait after a reader opened before writing, s (pitfall (a)).
        drain_timeout_s: how long to wait for the reader to read the last bytes, s.
    """

    def __init__(
        self,
        capture: str | Path,
        pty_dir: str | Path,
        speed: float = 1.0,
        loop: bool = False,
        start_s: float = 0.0,
        duration_s: float | None = None,
        unplug: Sequence[Unplug] = (),
        drop: Sequence[Drop] = (),
        wakeup_timeout_s: float | None = 0.5,
        settle_s: float = 0.1,
        drain_timeout_s: float = 10.0,
    ) -> None:
        if not speed > 0:
            raise ReplayError(f"--speed must be positive, got {speed}")
        self.capture = Path(capture)
        self.pty_dir = Path(pty_dir)
        self.speed = float(speed)
        self.loop = loop
        self.wakeup_timeout_s = wakeup_timeout_s
        self.settle_s = settle_s
        self.drain_timeout_s = drain_timeout_s
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._errors: list[str] = []
        reader = CaptureReader(self.capture)
        self.manifest = reader.manifest
        per_port: dict[int, list[tuple[int, bytes]]] = {int(p["index"]): [] for p in reader.ports}
        lo_ns = int(start_s * 1e9)
        hi_ns = None if duration_s is None else lo_ns + int(duration_s * 1e9)
        # Records are in read order (host_ns rises, up to a few ms of jitter between ports), so
        # reading stops a margin after the end of the chosen range.
        all_records = []
        t_first: int | None = None
        for rec in reader:
            t_first = rec.host_ns if t_first is None else min(t_first, rec.host_ns)
            if hi_ns is not None and rec.host_ns - t_first > hi_ns + _READ_MARGIN_NS:
                break
            all_records.append(rec)
        for rec in all_records:
            rel = rec.host_ns - t_first
            if rel < lo_ns or (hi_ns is not None and rel >= hi_ns):
                continue
            if rec.port not in per_port:
                log.warning("%s: record for port %d not in the manifest; skipped", self.capture, rec.port)
                continue
            per_port[rec.port].append((rec.host_ns, rec.data))
        names = [_port_name(p) for p in reader.ports]
        if len(set(names)) != len(names):
            raise ReplayError(f"{self.capture}: two ports would share a pty name ({', '.join(names)})")
        self.players: list[_PortPlayer] = []
        for entry in reader.ports:
            recs = per_port[int(entry["index"])]
            if not recs:
                log.warning("%s: port %s has no records in the chosen range", self.capture, _port_name(entry))
                continue
            recs.sort(key=lambda r: r[0])
            t0 = recs[0][0]
            rel = [(t - t0, d) for t, d in recs]
            name = _port_name(entry)
            mine_u = [u for u in unplug if u.port in (name, entry["index"])]
            mine_d = [d for d in drop if d.port in (name, entry["index"])]
            self.players.append(_PortPlayer(self, entry, rel, mine_u, mine_d, trim=lo_ns > 0))
        if not self.players:
            raise RecordingError(f"{self.capture}: no records to replay in the chosen time range")
        known = {p.name for p in self.players} | {p.index for p in self.players}
        for fault in list(unplug) + list(drop):
            if fault.port not in known:
                raise ReplayError(f"fault for unknown port {fault.port!r}; ports are "
                                  f"{', '.join(p.name for p in self.players)}")
        self._started = False

    @property
    def links(self) -> dict[str, Path]:
        """Port name -> symlink path."""
        return {p.name: p.link for p in self.players}

    def original_stream(self, name: str) -> bytes:
        """The bytes this replay plays on one port, concatenated (for comparisons)."""
        for p in self.players:
            if p.name == name:
                return b"".join(p.datas)
        raise KeyError(name)

    def start(self) -> Replayer:
        if self._started:
            raise RuntimeError("Replayer already started")
        try:
            self.pty_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ReplayError(f"{self.pty_dir}: cannot create the pty folder ({exc.strerror})") from None
        for p in self.players:
            if p.link.exists() and not p.link.is_symlink():
                raise ReplayError(f"{p.link}: exists and is not a symlink; choose an empty --pty folder")
        self._started = True
        for p in self.players:
            p.thread.start()
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not all(p.link.is_symlink() or not p.thread.is_alive()
                                                      for p in self.players):
            time.sleep(0.005)
        return self

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait until every port is done; ``True`` if they are."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        for p in self.players:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            p.thread.join(left)
        return all(not p.thread.is_alive() for p in self.players)

    def stop(self) -> None:
        """Stop playing, close every pty and remove the symlinks (idempotent)."""
        self._stop.set()
        for p in self.players:
            if p.thread.is_alive():
                p.thread.join(5.0)
        for p in self.players:
            p.unplug()

    @property
    def errors(self) -> list[str]:
        return list(self._errors)

    def status(self) -> list[ReplayPortStatus]:
        with self._lock:
            return [p.status for p in self.players]

    def __enter__(self) -> Replayer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
