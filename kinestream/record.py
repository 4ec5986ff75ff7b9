"""Record live serial ports byte-exactly into a ``.kcap`` capture.

:class:`Recorder` reads every port of a :class:`~kinestream.config.BoxConfig` with a
:class:`~kinestream.drivers.serial_port.PortReader` and writes each chunk, as read, with its host
monotonic time into a :class:`~kinestream.capture.CaptureWriter`.

Xbus ports are configured first (``configure=True``): on every open the host conversation of
:func:`~kinestream.drivers.xbus_device.configure_device` runs, and only the bytes after the
device's GoToMeasurementAck are recorded, so the capture holds the measurement stream alone, the
same as a capture of a device that was already streaming. The DeviceIDs reported go into the
manifest (``device_id`` of each port entry). With ``configure=False`` every byte read is recorded
(WakeUp and all).

The manifest is written once the ports have connected (or after ``connect_timeout_s``), so it can
name the devices; chunks read meanwhile wait in the reader's queue. A port that fails is reopened
(and reconfigured) by the reader while the others keep recording; :class:`RecordStats` reports it.
A configured Xbus device that sends WakeUp while measuring has restarted: its port is closed and
opened again so the whole conversation runs anew.
Stopping (``stop`` event, ``duration_s``, Ctrl-C / SIGTERM in the CLI) reads what the kernel still
buffers, writes it, then flushes and closes the file.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from kinestream.capture import CaptureWriter
from kinestream.config import BoxConfig
from kinestream.drivers.khub import KhubParser
from kinestream.drivers.serial_port import Chunk, PortReader, PortSpec, PortStatus
from kinestream.drivers.xbus import MID_MTDATA2, MID_WAKEUP, XbusParser
from kinestream.drivers.xbus_device import XbusSession, configure_hook
from kinestream.errors import RecordingError

log = logging.getLogger(__name__)

SOFTWARE = "kinestream-record/1"


@dataclass(frozen=True)
class PortRecordStats:
    """Progress of one recorded port.

    Attributes:
        name: port name.
        bytes: bytes written to the capture.
        samples: IMU samples seen in them (MTData2 messages, or khub frames).
        dropped_bytes: bytes the framing check could not use (garbage, broken messages).
        errors: port failures (disconnects) plus failed configurations.
        port: the reader's :class:`~kinestream.drivers.serial_port.PortStatus`.
    """

    name: str
    bytes: int
    samples: int
    dropped_bytes: int
    errors: int
    port: PortStatus


@dataclass(frozen=True)
class RecordStats:
    """Progress of a recording.

    Attributes:
        path: the capture file.
        elapsed_s: wall time since recording started, s.
        ports: one :class:`PortRecordStats` per configured port.
        records: records written.
        device_ids: port index -> DeviceID of configured Xbus ports.
        write_errors: failed writes to the capture (disk full, I/O error); recording goes on.
        records_lost: records that could not be written because of them.
        last_write_error: the last such error (e.g. "No space left on device"), or None.
    """

    path: Path
    elapsed_s: float
    ports: list[PortRecordStats]
    records: int
    device_ids: dict[int, int]
    write_errors: int = 0
    records_lost: int = 0
    last_write_error: str | None = None


class _Counter:
    """Counts samples and unusable bytes in one port's stream (checks framing only)."""

    def __init__(self, protocol: str, sensors: dict[int, str]) -> None:
        self.protocol = protocol
        self.samples = 0
        self.bytes = 0
        self.wakeups = 0
        self._xbus = XbusParser() if protocol == "xbus" else None
        self._khub = KhubParser(sensors) if protocol == "khub" else None

    def feed(self, data: bytes) -> bool:
        """Count one chunk; True when it holds a WakeUp (an Xbus device that restarted)."""
        self.bytes += len(data)
        if self._xbus is not None:
            msgs = self._xbus.feed(data)
            self.samples += sum(1 for m in msgs if m.mid == MID_MTDATA2)
            if any(m.mid == MID_WAKEUP for m in msgs):
                self.wakeups += 1
                return True
        else:
            self.samples += len(self._khub.feed(data))
        return False

    @property
    def dropped_bytes(self) -> int:
        return self._xbus.stats.dropped_bytes if self._xbus is not None else self._khub.stats.dropped_bytes


class Recorder:
    """Record the ports of a box into one ``.kcap`` file.

    Args:
        config: the box; its ports are recorded with their configured paths.
        out: capture file to create (never overwritten).
        configure: run the Xbus configuration conversation on every open.
        connect_timeout_s: wait at most this long for all ports before writing the manifest, s.
        conversation_timeout_s, conversation_retries: per-step timeout (s) and tries of the Xbus
            conversation.
        backoff_min_s, backoff_max_s: reconnect back-off, s.
        low_latency: ask for low-latency mode on each port.
        flush_s: the capture is flushed and fsynced at least this often, s (a crash or kill -9
            loses at most this much plus the read latency).
    """

    def __init__(
        self,
        config: BoxConfig,
        out: str | Path,
        configure: bool = True,
        connect_timeout_s: float = 5.0,
        conversation_timeout_s: float = 0.5,
        conversation_retries: int = 3,
        backoff_min_s: float = 0.5,
        backoff_max_s: float = 10.0,
        low_latency: bool = True,
        flush_s: float = 0.5,
    ) -> None:
        self.config = config
        self.flush_s = float(flush_s)
        self.out = Path(out)
        if self.out.exists():
            raise RecordingError(f"{self.out}: file exists; captures are never overwritten, "
                                 "choose a new name")
        self.configure = configure
        self.connect_timeout_s = connect_timeout_s
        self.device_ids: dict[int, int] = {}
        self.config_failures = [0] * len(config.ports)
        self._counters = [_Counter(p.protocol, p.sensors) for p in config.ports]
        self._lock = threading.Lock()
        self._hook = configure_hook(config.ports, conversation_timeout_s, conversation_retries,
                                    on_session=self._on_session)
        self._reader = PortReader(
            [PortSpec(p.name, p.path, p.baud) for p in config.ports],
            queue_size=65536,
            low_latency=low_latency,
            on_open=self._on_open if configure else None,
            backoff_min_s=backoff_min_s,
            backoff_max_s=backoff_max_s,
        )
        self._writer: CaptureWriter | None = None
        self._t0 = 0.0

    def _on_session(self, index: int, session: XbusSession) -> None:
        with self._lock:
            self.device_ids[index] = session.device_id

    def _on_open(self, index: int, ser) -> tuple[int, bytes] | None:
        try:
            return self._hook(index, ser)
        except Exception:
            with self._lock:
                self.config_failures[index] += 1
            raise

    def _manifest(self) -> tuple[list[dict], dict]:
        ports = self.config.manifest_ports()
        with self._lock:
            for i, entry in enumerate(ports):
                if i in self.device_ids:
                    entry["device_id"] = f"0x{self.device_ids[i]:08X}"
        extra = {
            "software": SOFTWARE,
            "box_id": self.config.box_id,
            "start_utc": datetime.now(UTC).isoformat(timespec="milliseconds"),
            "host": socket.gethostname(),
            "configured": self.configure,
        }
        return ports, extra

    def _write(self, chunk: Chunk) -> None:
        self._writer.write(chunk.host_ns, chunk.port, chunk.data)
        if self._counters[chunk.port].feed(chunk.data) and self.configure:
            name = self.config.ports[chunk.port].name
            log.warning("%s: device sent WakeUp while measuring (it restarted); configuring it again", name)
            self._reader.reopen(chunk.port, "device restarted (WakeUp); configuring it again")

    def stats(self) -> RecordStats:
        """Current progress."""
        status = self._reader.status()
        ports = []
        for i, p in enumerate(self.config.ports):
            c = self._counters[i]
            st = status[i]
            ports.append(PortRecordStats(p.name, c.bytes, c.samples, c.dropped_bytes,
                                         st.disconnects + self.config_failures[i], st))
        with self._lock:
            ids = dict(self.device_ids)
        w = self._writer
        return RecordStats(self.out, time.monotonic() - self._t0 if self._t0 else 0.0, ports,
                           w.records if w else 0, ids, w.write_errors if w else 0,
                           w.records_lost if w else 0, w.last_write_error if w else None)

    def run(
        self,
        stop: threading.Event | None = None,
        duration_s: float | None = None,
        progress: Callable[[RecordStats], None] | None = None,
        progress_every_s: float = 0.5,
    ) -> RecordStats:
        """Record until ``stop`` is set or ``duration_s`` (s) has passed; returns the final stats.

        ``progress`` is called about every ``progress_every_s`` seconds from this thread.
        """
        stop = stop or threading.Event()
        self._t0 = time.monotonic()
        self._reader.start()
        try:
            self._reader.wait_connected(self.connect_timeout_s if duration_s is None
                                        else min(self.connect_timeout_s, duration_s))
            missing = [s.name for s in self._reader.status() if not s.connected]
            if missing:
                log.warning("recording without %s (not connected yet; retried in the background)",
                            ", ".join(missing))
            ports, extra = self._manifest()
            self._writer = CaptureWriter(self.out, ports, extra, flush_s=self.flush_s)
            end = None if duration_s is None else self._t0 + duration_s
            next_progress = time.monotonic()
            while not stop.is_set() and (end is None or time.monotonic() < end):
                chunk = self._reader.get(timeout_s=0.05)
                if chunk is not None:
                    self._write(chunk)
                    for more in self._reader.drain():
                        self._write(more)
                if progress is not None and time.monotonic() >= next_progress:
                    progress(self.stats())
                    next_progress = time.monotonic() + progress_every_s
        finally:
            self._reader.stop()
            if self._writer is not None:
                for chunk in self._reader.drain():
                    self._write(chunk)
                self._writer.close()
        final = self.stats()
        if progress is not None:
            progress(final)
        log.info("recorded %s: %d records in %.1f s", self.out, final.records, final.elapsed_s)
        return final
