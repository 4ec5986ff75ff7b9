"""The ``.kcap`` capture file (``kinestream-capture/1``, protocols.md §3).

A capture is a byte-exact log of one or more serial ports::

    magic     8 bytes  b"KSCAP1\\n\\0"
    mlen      u32 LE   length of the manifest
    manifest  mlen bytes, UTF-8 JSON: {"format": "kinestream-capture/1", "ports": [...], ...}
    records   until end of file: host_ns u64 LE | port u16 LE | len u32 LE | len bytes

``host_ns`` is the host monotonic clock (ns) when the chunk was read from the port.

:class:`CaptureWriter` appends records and flushes + fsyncs at least every ``flush_s`` seconds, so a
power loss loses at most that much. It never overwrites: opening an existing path raises
:class:`~kinestream.errors.RecordingError`. A failed write (disk full, I/O error) never raises: the
file is cut back to its last whole record, the records of that flush are counted as lost
(``records_lost``, ``write_errors``, ``last_write_error``) and the next flush tries again, so
recording resumes by itself once space is free and the file never holds a broken record.
:class:`CaptureReader` iterates the records and stops at a partial last record, counting its bytes
in ``truncated_bytes``.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

from kinestream.errors import RecordingError

log = logging.getLogger(__name__)

MAGIC = b"KSCAP1\n\0"
FORMAT = "kinestream-capture/1"
_MLEN = struct.Struct("<I")
_RECORD_HEADER = struct.Struct("<QHI")
#: Largest record payload a reader accepts (a larger length field means a corrupt file).
MAX_RECORD_BYTES = 64 * 1024 * 1024
#: Buffered record bytes that trigger a write before the next flush time.
_WRITE_BYTES = 64 * 1024
_PROTOCOLS = ("xbus", "khub")


class CaptureRecord(NamedTuple):
    """One chunk read from a serial port.

    Attributes:
        host_ns: host monotonic clock when the chunk was read, ns.
        port: port index (``manifest["ports"][i]["index"]``).
        data: the bytes exactly as read.
    """

    host_ns: int
    port: int
    data: bytes


def _validate_ports(ports: list[dict], where: str) -> list[dict]:
    if not isinstance(ports, list) or not ports:
        raise RecordingError(f"{where}: 'ports' must be a non-empty list of port entries")
    seen: set[int] = set()
    for i, entry in enumerate(ports):
        if not isinstance(entry, dict):
            raise RecordingError(f"{where}: ports[{i}] is not an object")
        index = entry.get("index")
        if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < 65536:
            raise RecordingError(f"{where}: ports[{i}] needs an integer 'index' in 0..65535")
        if index in seen:
            raise RecordingError(f"{where}: port index {index} appears twice")
        seen.add(index)
        protocol = entry.get("protocol")
        if protocol not in _PROTOCOLS:
            raise RecordingError(
                f"{where}: ports[{i}] has protocol {protocol!r}; expected one of {', '.join(_PROTOCOLS)}"
            )
        if protocol == "xbus" and not isinstance(entry.get("segment"), str):
            raise RecordingError(f"{where}: xbus port {index} needs a 'segment' name")
        if protocol == "khub" and not isinstance(entry.get("sensors"), dict):
            raise RecordingError(f"{where}: khub port {index} needs a 'sensors' map (index -> segment)")
    return ports


class CaptureWriter:
    """Append-only writer of a ``.kcap`` file.

    Args:
        path: file to create. It must not exist (an existing file is never overwritten:
            :class:`RecordingError`).
        ports: manifest port entries, e.g. ``{"index": 0, "segment": "pelvis", "protocol": "xbus",
            "baud": 921600}`` or ``{"index": 0, "protocol": "khub", "sensors": {"0": "pelvis"}}``.
        extra_manifest: further manifest keys (start time UTC, host, device ids ...).
        flush_s: the file is flushed and fsynced at least this often (seconds, host clock).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        ports: list[dict],
        extra_manifest: dict | None = None,
        flush_s: float = 1.0,
    ) -> None:
        self.path = Path(path)
        self._ports = _validate_ports(list(ports), str(self.path))
        self._port_ids = {int(p["index"]) for p in self._ports}
        manifest = dict(extra_manifest or {})
        manifest["format"] = FORMAT
        manifest["ports"] = self._ports
        try:
            blob = json.dumps(manifest).encode("utf-8")
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"{self.path}: manifest is not JSON-serialisable ({exc})") from None
        self.flush_s = float(flush_s)
        self.records = 0
        self.bytes_written = 0
        self.records_lost = 0
        self.bytes_lost = 0
        self.write_errors = 0
        self.last_write_error: str | None = None
        try:
            self._f = self._open_file()
        except FileExistsError:
            raise RecordingError(
                f"{self.path}: file exists; captures are never overwritten, choose a new name"
            ) from None
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot create capture file ({exc.strerror})") from None
        self._buf = bytearray(MAGIC + _MLEN.pack(len(blob)) + blob)
        self._pending = (0, 0)  # records, payload bytes in the buffer
        self._good = 0  # file offset after the last whole record on disk
        self._failing = False
        self._sync()
        if self.write_errors:
            self._f.close()
            raise RecordingError(f"{self.path}: cannot write the capture header ({self.last_write_error})")
        self._last_sync = time.monotonic()

    def _open_file(self):
        """The unbuffered file object (buffering is done here, so a failed write can be undone)."""
        return open(self.path, "xb", buffering=0)

    @property
    def manifest_ports(self) -> list[dict]:
        return self._ports

    def write(self, host_ns: int, port: int, data: bytes) -> None:
        """Append one record (host monotonic ns, port index, raw bytes)."""
        if self._f.closed:
            raise RecordingError(f"{self.path}: write after close")
        if port not in self._port_ids:
            raise RecordingError(f"{self.path}: port {port} is not in the manifest")
        self._buf += _RECORD_HEADER.pack(int(host_ns), port, len(data))
        self._buf += data
        self.records += 1
        self.bytes_written += len(data)
        n, b = self._pending
        self._pending = (n + 1, b + len(data))
        now = time.monotonic()
        if now - self._last_sync >= self.flush_s:
            self._sync()
            self._last_sync = now
        elif len(self._buf) >= _WRITE_BYTES:
            self._commit()

    def flush(self) -> None:
        """Flush and fsync now."""
        if not self._f.closed:
            self._sync()

    def _commit(self) -> bool:
        """Write the buffer; on failure cut the file back to its last whole record. True if written."""
        data = bytes(self._buf)
        try:
            done = 0
            while done < len(data):
                n = self._f.write(data[done:] if done else data)
                if not n:
                    raise OSError(errno.EIO, "write returned 0 bytes")
                done += n
        except OSError as exc:
            self._lost(exc)
            return False
        self._good += len(self._buf)
        self._buf.clear()
        self._pending = (0, 0)
        if self._failing:
            self._failing = False
            log.warning("%s: writing again after %d failed writes (%d records lost so far)", self.path,
                        self.write_errors, self.records_lost)
        return True

    def _lost(self, exc: OSError) -> None:
        n, b = self._pending
        self.records -= n
        self.bytes_written -= b
        self.records_lost += n
        self.bytes_lost += b
        self.write_errors += 1
        self.last_write_error = exc.strerror or str(exc)
        self._buf.clear()
        self._pending = (0, 0)
        try:
            self._f.truncate(self._good)
            self._f.seek(self._good)
        except OSError as exc2:
            log.error("%s: cannot cut the file back after a failed write (%s)", self.path, exc2.strerror)
        if not self._failing:
            self._failing = True
            log.error("%s: write failed (%s); %d records lost, retrying at the next flush", self.path,
                      self.last_write_error, n)

    def _sync(self) -> None:
        if self._commit():
            try:
                os.fsync(self._f.fileno())
            except OSError as exc:
                self.write_errors += 1
                self.last_write_error = exc.strerror or str(exc)
                log.error("%s: fsync failed (%s)", self.path, self.last_write_error)

    def close(self) -> None:
        """Flush, fsync and close (idempotent; a failed last write is counted, not raised)."""
        if not self._f.closed:
            self._sync()
            try:
                self._f.close()
            except OSError as exc:
                self.write_errors += 1
                self.last_write_error = exc.strerror or str(exc)
            log.debug("closed %s: %d records, %d bytes", self.path, self.records, self.bytes_written)

    def __enter__(self) -> CaptureWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class CaptureReader:
    """Reader of a ``.kcap`` file; iterating yields :class:`CaptureRecord` in file order.

    Attributes:
        manifest: the manifest dict (unknown keys kept).
        ports: ``manifest["ports"]``.
        truncated_bytes: bytes of a partial last record (0 for a complete file); valid after a full
            iteration.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        try:
            with open(self.path, "rb") as f:
                head = f.read(len(MAGIC) + _MLEN.size)
                if len(head) < len(MAGIC) or head[: len(MAGIC)] != MAGIC:
                    raise RecordingError(f"{self.path}: not a kinestream capture (wrong magic bytes)")
                if len(head) < len(MAGIC) + _MLEN.size:
                    raise RecordingError(f"{self.path}: capture header is cut short")
                (mlen,) = _MLEN.unpack_from(head, len(MAGIC))
                blob = f.read(mlen)
        except FileNotFoundError:
            raise RecordingError(f"{self.path}: no such file") from None
        except IsADirectoryError:
            raise RecordingError(f"{self.path}: is a directory, expected a .kcap file") from None
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot read ({exc.strerror})") from None
        if len(blob) < mlen:
            raise RecordingError(f"{self.path}: manifest is cut short ({len(blob)} of {mlen} bytes)")
        try:
            manifest = json.loads(blob.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise RecordingError(f"{self.path}: manifest is not valid UTF-8 JSON ({exc})") from None
        if not isinstance(manifest, dict):
            raise RecordingError(f"{self.path}: manifest is not a JSON object")
        fmt = manifest.get("format")
        if fmt != FORMAT:
            raise RecordingError(f"{self.path}: unknown capture format {fmt!r} (this reader knows {FORMAT})")
        self.manifest: dict = manifest
        self.ports: list[dict] = _validate_ports(manifest.get("ports"), f"{self.path} manifest")
        self._data_offset = len(MAGIC) + _MLEN.size + mlen
        self.truncated_bytes = 0

    def __iter__(self) -> Iterator[CaptureRecord]:
        return self.records()

    def records(self, chunk_bytes: int = 1 << 20) -> Iterator[CaptureRecord]:
        """Yield the records; stops cleanly at a partial last record (see ``truncated_bytes``)."""
        hsize = _RECORD_HEADER.size
        self.truncated_bytes = 0
        with open(self.path, "rb") as f:
            f.seek(self._data_offset)
            buf = b""
            pos = 0
            while True:
                chunk = f.read(chunk_bytes)
                if chunk:
                    buf = buf[pos:] + chunk
                    pos = 0
                eof = not chunk
                while len(buf) - pos >= hsize:
                    host_ns, port, n = _RECORD_HEADER.unpack_from(buf, pos)
                    if n > MAX_RECORD_BYTES:
                        rest = len(buf) - pos + len(f.read())
                        log.warning("%s: record length %d is implausible; %d bytes ignored",
                                    self.path, n, rest)
                        self.truncated_bytes = rest
                        return
                    end = pos + hsize + n
                    if end > len(buf):
                        break
                    yield CaptureRecord(host_ns, port, buf[pos + hsize : end])
                    pos = end
                if eof:
                    self.truncated_bytes = len(buf) - pos
                    if self.truncated_bytes:
                        log.warning("%s: partial last record (%d bytes) ignored", self.path,
                                    self.truncated_bytes)
                    return

    def port(self, index: int) -> dict:
        """The manifest entry of one port index."""
        for p in self.ports:
            if p["index"] == index:
                return p
        raise RecordingError(f"{self.path}: port {index} is not in the manifest")
