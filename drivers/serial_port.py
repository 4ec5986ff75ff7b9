"""Live serial ports: read every configured port from one thread, survive unplugging.

:class:`PortReader` owns a set of serial ports (e.g. seven Xbus IMUs or one khub hub):

- **one reader thread** waits on all open ports with :mod:`selectors` and reads whatever arrived
  with a single non-blocking ``os.read`` per ready port. Reading and framing 7 ports at the full
  921600-baud line rate costs well under 10 % of one core (shared/notes/zenoh-serial.md §4), so one
  thread is enough. Every chunk is delivered as a :class:`Chunk` ``(host_ns, port, data)`` where
  ``host_ns`` is :func:`time.monotonic_ns` right after the read.
- **one connector thread per port** opens it (``exclusive=True``, optional low-latency mode), runs an
  optional ``on_open`` hook (the Xbus configuration conversation, :mod:`kinestream.drivers.xbus_device`)
  and hands the open port to the reader thread. Opening never blocks the other ports.
- a port that fails (``SerialException``, ``OSError`` such as EIO, or ``b''`` after the selector
  reported it readable, which is how a vanished pty/USB device shows up) is closed and reopened
  with exponential back-off, 0.5 s doubling to 10 s, while the other ports keep flowing. Its
  :class:`PortStatus` reports the outage (connected flag, since when, last error, reconnect count).
- chunks go either to a ``sink`` callback (called in the reader thread; it must be quick) or to a
  bounded queue read with :meth:`PortReader.get`. When the queue is full the chunk is dropped and
  counted in :attr:`PortStatus.overflows`; the reader never blocks.

:meth:`PortReader.stop` sets a :class:`threading.Event`, reads what is still buffered in the
kernel, closes every port and joins the threads.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import selectors
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from typing import NamedTuple

import serial

log = logging.getLogger(__name__)

#: Largest single read, bytes (far above what 8 ms of 921600 baud delivers).
READ_BYTES = 65536
BACKOFF_MIN_S = 0.5
BACKOFF_MAX_S = 10.0
#: On stop, keep reading until the ports have been quiet this long, s.
FINAL_READ_S = 0.05
#: ... but for at most this long (ports that keep streaming), s.
FINAL_READ_MAX_S = 0.25


class Chunk(NamedTuple):
    """Bytes read from one port.

    Attributes:
        host_ns: host monotonic clock right after the read, ns (:func:`time.monotonic_ns`).
        port: index of the port in the list given to :class:`PortReader`.
        data: the bytes exactly as read.
    """

    host_ns: int
    port: int
    data: bytes


@dataclass(frozen=True)
class PortSpec:
    """What :class:`PortReader` needs to open one port.

    Attributes:
        name: label used in logs and status (e.g. the segment or ``hub0``).
        path: device path as configured (``/dev/serial/by-id/...``, a pty, a symlink); opened as is.
        baud: line rate, bit/s (ignored by ptys).
    """

    name: str
    path: str
    baud: int = 921600


@dataclass(frozen=True)
class PortStatus:
    """Health of one port (a snapshot).

    Attributes:
        index, name, path: which port.
        connected: the port is open and being read.
        since_utc: ISO 8601 UTC time of the last change of ``connected`` (or of the start).
        since_ns: the same instant on the host monotonic clock, ns.
        last_error: text of the most recent open/read error, or ``None``.
        connects: successful opens (including the first).
        reconnects: successful opens after the first one (``connects - 1``).
        disconnects: times an open port failed and was closed.
        failed_opens: open attempts that failed (missing device, lock held, ``on_open`` error).
        bytes: bytes delivered from this port.
        chunks: chunks delivered from this port.
        overflows: chunks dropped because the output queue was full.
    """

    index: int
    name: str
    path: str
    connected: bool = False
    since_utc: str = ""
    since_ns: int = 0
    last_error: str | None = None
    connects: int = 0
    reconnects: int = 0
    disconnects: int = 0
    failed_opens: int = 0
    bytes: int = 0
    chunks: int = 0
    overflows: int = 0


#: ``on_open(index, ser)`` runs in the port's connector thread after each successful open. It may
#: talk to the device (e.g. configure it). It returns the bytes it read that belong to the data
#: stream as ``(host_ns, data)``, or ``None``; raising an exception aborts this open (the port is
#: closed and retried with back-off).
OnOpen = Callable[[int, serial.Serial], "tuple[int, bytes] | None"]


def _utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


class _Port:
    """Mutable per-port state shared by the connector and reader threads (guarded by a lock)."""

    def __init__(self, index: int, spec: PortSpec) -> None:
        self.index = index
        self.spec = spec
        now_ns = time.monotonic_ns()
        self.status = PortStatus(index=index, name=spec.name, path=spec.path,
                                 since_utc=_utc_now(), since_ns=now_ns)
        self.ser: serial.Serial | None = None
        self.need_connect = threading.Event()
        self.need_connect.set()
        self.thread: threading.Thread | None = None


class PortReader:
    """Read many serial ports from one thread, reconnecting each on its own.

    Args:
        ports: the ports; their position is the port index in each :class:`Chunk`.
        sink: called with every :class:`Chunk` in the reader thread; if ``None`` chunks are queued
            for :meth:`get`.
        queue_size: capacity of the chunk queue (chunks); a full queue drops and counts.
        exclusive: open with an exclusive lock (a second opener fails instead of stealing bytes).
        low_latency: try ``set_low_latency_mode(True)`` (FTDI latency timer); ignored where the
            device does not support it (e.g. a pty raises ``ValueError``).
        on_open: see :data:`OnOpen`.
        backoff_min_s, backoff_max_s: reconnect back-off bounds, s (doubles after each failure).
        read_timeout_s: pyserial ``timeout`` used by ``on_open`` conversations, s.
    """

    def __init__(
        self,
        ports: Sequence[PortSpec],
        sink: Callable[[Chunk], None] | None = None,
        queue_size: int = 4096,
        exclusive: bool = True,
        low_latency: bool = False,
        on_open: OnOpen | None = None,
        backoff_min_s: float = BACKOFF_MIN_S,
        backoff_max_s: float = BACKOFF_MAX_S,
        read_timeout_s: float = 0.05,
    ) -> None:
        if not ports:
            raise ValueError("PortReader needs at least one port")
        self._ports = [_Port(i, spec) for i, spec in enumerate(ports)]
        self._sink = sink
        self._queue: queue.Queue[Chunk] = queue.Queue(maxsize=queue_size)
        self._exclusive = exclusive
        self._low_latency = low_latency
        self._on_open = on_open
        self._backoff = (float(backoff_min_s), float(backoff_max_s))
        self._read_timeout_s = read_timeout_s
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._handover: queue.SimpleQueue[tuple[int, serial.Serial, tuple[int, bytes] | None]] = (
            queue.SimpleQueue())
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._reader: threading.Thread | None = None
        self._started = False
        self._reopen: dict[int, str] = {}  # port index -> reason, handled by the reader thread

    # ------------------------------------------------------------------ public API
    def start(self) -> PortReader:
        """Start the reader and connector threads (returns ``self``)."""
        if self._started:
            raise RuntimeError("PortReader already started")
        self._started = True
        self._reader = threading.Thread(target=self._read_loop, name="serial-reader", daemon=True)
        self._reader.start()
        for port in self._ports:
            port.thread = threading.Thread(target=self._connect_loop, args=(port,),
                                           name=f"serial-connect-{port.spec.name}", daemon=True)
            port.thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop: read what is still buffered, close every port, join the threads (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._wake()
        deadline = time.monotonic() + timeout_s
        for t in [self._reader] + [p.thread for p in self._ports]:
            if t is not None:
                t.join(max(0.0, deadline - time.monotonic()))
        # Ports handed over but never registered (stop raced with an open).
        while True:
            try:
                _, ser, _ = self._handover.get_nowait()
            except queue.Empty:
                break
            ser.close()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> PortReader:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._started and not self._stop.is_set()

    def get(self, timeout_s: float | None = None) -> Chunk | None:
        """Next queued chunk, or ``None`` after ``timeout_s`` (only without a ``sink``)."""
        try:
            return self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def drain(self) -> list[Chunk]:
        """All chunks queued right now (only without a ``sink``)."""
        out = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out

    def reopen(self, index: int, reason: str) -> None:
        """Close port ``index`` and open it again (``on_open`` runs again), e.g. after the device
        restarted and must be configured anew; counted and logged as a disconnect with ``reason``."""
        with self._lock:
            self._reopen[index] = reason
        self._wake()

    def status(self) -> list[PortStatus]:
        """A snapshot of every port's :class:`PortStatus`, in port order."""
        with self._lock:
            return [p.status for p in self._ports]

    def wait_connected(self, timeout_s: float, ports: Sequence[int] | None = None) -> bool:
        """Wait until the given ports (default: all) are connected; ``True`` if they are."""
        want = list(range(len(self._ports))) if ports is None else list(ports)
        deadline = time.monotonic() + timeout_s
        while True:
            st = self.status()
            if all(st[i].connected for i in want):
                return True
            if time.monotonic() >= deadline or self._stop.is_set():
                return False
            time.sleep(0.01)

    # ------------------------------------------------------------------ internals
    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"\0")

    def _update(self, port: _Port, **changes) -> None:
        with self._lock:
            port.status = replace(port.status, **changes)

    def _open(self, port: _Port) -> serial.Serial:
        spec = port.spec
        ser = serial.Serial(spec.path, spec.baud, timeout=self._read_timeout_s,
                            write_timeout=1.0, exclusive=self._exclusive)
        if self._low_latency:
            try:
                ser.set_low_latency_mode(True)
            except (ValueError, OSError, NotImplementedError) as exc:
                log.debug("%s: low-latency mode not available (%s)", spec.name, exc)
        return ser

    def _connect_loop(self, port: _Port) -> None:
        lo, hi = self._backoff
        delay = lo
        first = True
        while not self._stop.is_set():
            if not port.need_connect.wait(0.1):
                continue
            if not first:
                # A port that just failed is retried after the back-off, not at once.
                if self._stop.wait(delay):
                    return
            first = False
            ser = None
            try:
                ser = self._open(port)
                leftover = self._on_open(port.index, ser) if self._on_open else None
            except Exception as exc:  # noqa: BLE001 - any open/conversation failure means retry
                if ser is not None:
                    ser.close()
                text = _error_text(exc)
                if text != port.status.last_error:
                    log.warning("%s (%s): cannot open: %s; retrying in %.1f s",
                                port.spec.name, port.spec.path, text, delay)
                self._update(port, last_error=text, failed_opens=port.status.failed_opens + 1)
                delay = min(delay * 2.0, hi)
                continue
            port.need_connect.clear()
            delay = lo
            self._handover.put((port.index, ser, leftover))
            self._wake()

    def _deliver(self, port: _Port, host_ns: int, data: bytes) -> None:
        chunk = Chunk(host_ns, port.index, data)
        if self._sink is not None:
            try:
                self._sink(chunk)
            except Exception:  # noqa: BLE001 - a faulty listener must not kill the reader
                log.exception("%s: chunk sink failed", port.spec.name)
            self._update(port, bytes=port.status.bytes + len(data), chunks=port.status.chunks + 1)
            return
        try:
            self._queue.put_nowait(chunk)
        except queue.Full:
            overflows = port.status.overflows + 1
            if overflows == 1 or overflows % 1000 == 0:
                log.warning("%s: output queue full, %d chunks dropped so far", port.spec.name, overflows)
            self._update(port, overflows=overflows)
            return
        self._update(port, bytes=port.status.bytes + len(data), chunks=port.status.chunks + 1)

    def _register(self, sel: selectors.BaseSelector) -> None:
        while True:
            try:
                index, ser, leftover = self._handover.get_nowait()
            except queue.Empty:
                return
            port = self._ports[index]
            if self._stop.is_set():
                ser.close()
                continue
            port.ser = ser
            sel.register(ser.fileno(), selectors.EVENT_READ, port)
            st = port.status
            self._update(port, connected=True, since_utc=_utc_now(), since_ns=time.monotonic_ns(),
                         connects=st.connects + 1, reconnects=st.connects)
            log.info("%s (%s): connected", port.spec.name, port.spec.path)
            if leftover is not None and leftover[1]:
                self._deliver(port, leftover[0], leftover[1])

    def _disconnect(self, sel: selectors.BaseSelector, port: _Port, reason: str) -> None:
        ser = port.ser
        if ser is not None:
            with contextlib.suppress(KeyError, ValueError):
                sel.unregister(ser.fileno())
            with contextlib.suppress(OSError, serial.SerialException):
                ser.close()
        port.ser = None
        st = port.status
        self._update(port, connected=False, since_utc=_utc_now(), since_ns=time.monotonic_ns(),
                     last_error=reason, disconnects=st.disconnects + 1)
        log.warning("%s (%s): disconnected (%s); reconnecting", port.spec.name, port.spec.path, reason)
        port.need_connect.set()

    def _read_port(self, sel: selectors.BaseSelector, port: _Port) -> bool:
        """Read one ready port; ``False`` when nothing was there (would block)."""
        try:
            data = os.read(port.ser.fileno(), READ_BYTES)
        except BlockingIOError:
            return False
        except OSError as exc:
            self._disconnect(sel, port, _error_text(exc))
            return False
        host_ns = time.monotonic_ns()
        if not data:
            self._disconnect(sel, port, "end of file (device gone)")
            return False
        self._deliver(port, host_ns, data)
        return True

    def _read_loop(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._wake_r, selectors.EVENT_READ, None)
        try:
            while not self._stop.is_set():
                for key, _ in sel.select(timeout=0.5):
                    if key.data is None:
                        with contextlib.suppress(BlockingIOError):
                            os.read(self._wake_r, 4096)
                        continue
                    if key.data.ser is not None:
                        self._read_port(sel, key.data)
                if self._reopen:
                    with self._lock:
                        todo, self._reopen = self._reopen, {}
                    for index, reason in todo.items():
                        if self._ports[index].ser is not None:
                            self._disconnect(sel, self._ports[index], reason)
                self._register(sel)
            # Final pass: whatever the kernel still buffers (or delivers within FINAL_READ_S) is
            # delivered before closing. (A tty read with VMIN = 0 returns b'' when empty, so only
            # ports the selector reports readable are read, as in the main loop.)
            sel.unregister(self._wake_r)
            deadline = time.monotonic() + FINAL_READ_MAX_S
            while time.monotonic() < deadline:
                ready = [key.data for key, _ in sel.select(timeout=FINAL_READ_S) if key.data is not None]
                if not any([self._read_port(sel, port) for port in ready if port.ser is not None]):
                    break
        finally:
            for port in self._ports:
                if port.ser is not None:
                    with contextlib.suppress(OSError, serial.SerialException):
                        port.ser.close()
                    port.ser = None
                    self._update(port, connected=False, since_utc=_utc_now(), since_ns=time.monotonic_ns())
            sel.close()
