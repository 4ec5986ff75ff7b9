"""Angle tables on disk: the CSV of conventions.md (``time_s`` + 18 angles, degrees).

The writer is crash-safe: it appends, flushes and fsyncs at least every ``flush_s`` seconds, and
never overwrites an existing file (an existing file with the same header is appended to; a file
with another header is left alone and a new numbered file is started).
"""

from __future__ import annotations

import logging
import math
import os
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from kinestream.conventions import ANGLE_COLUMNS, TABLE_COLUMNS

log = logging.getLogger(__name__)


class AngleFileError(ValueError):
    """An angle table could not be read; the message names the file and the problem."""


def _fmt(x: float) -> str:
    return "" if not math.isfinite(x) else f"{x:.4f}"


def _free_path(path: Path, header: str) -> tuple[Path, bool]:
    """Path to write to and whether it already holds our header (append without a new header)."""
    candidate, n = path, 0
    while candidate.exists() and candidate.stat().st_size > 0:
        with open(candidate, encoding="utf-8", errors="replace") as f:
            if f.readline().rstrip("\r\n") == header:
                return candidate, True
        n += 1
        candidate = path.with_name(f"{path.stem}.{n}{path.suffix}")
    return candidate, False


def _drop_partial_last_row(path: Path) -> None:
    """Cut a row left half-written by a crash, so appended rows start on a line of their own."""
    with open(path, "rb+") as f:
        size = f.seek(0, os.SEEK_END)
        if size == 0:
            return
        f.seek(max(0, size - 4096))
        tail = f.read()
        if tail.endswith(b"\n"):
            return
        cut = tail.rfind(b"\n")
        if cut < 0:
            return  # a single line longer than 4 kB: not ours, leave it
        f.truncate(size - len(tail) + cut + 1)
        log.warning("%s: dropped a partial last row (%d bytes) before appending", path, len(tail) - cut - 1)


class AngleCsvWriter:
    """Append-only angle CSV writer.

    Args:
        path: output file (``.csv``).
        extra_columns: names of extra columns written after the 18 angles (quality, flags).
        flush_s: maximum time between flush+fsync calls, seconds.
    """

    def __init__(self, path: str | os.PathLike, extra_columns: Sequence[str] = (), flush_s: float = 1.0):
        self.extra_columns = tuple(extra_columns)
        header = ",".join(TABLE_COLUMNS + self.extra_columns)
        self.path, appending = _free_path(Path(path), header)
        if self.path != Path(path):
            log.warning("%s exists with other columns; writing to %s instead", path, self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if appending:
            _drop_partial_last_row(self.path)
        self._f = open(self.path, "a", encoding="utf-8", newline="")
        if not appending:
            self._f.write(header + "\n")
        self._flush_s = flush_s
        self._last_flush = time.monotonic()
        self.rows = 0

    def write(self, t_s: float, angles_deg: Sequence[float], extras: Sequence[float | str] = ()) -> None:
        """Append one row: time (s), 18 angles (deg, NaN -> empty) and the extra columns."""
        cells = [f"{t_s:.5f}"] + [_fmt(float(a)) for a in angles_deg]
        cells += [_fmt(float(e)) if not isinstance(e, str) else e for e in extras]
        self._f.write(",".join(cells) + "\n")
        self.rows += 1
        if time.monotonic() - self._last_flush >= self._flush_s:
            self.flush()

    def flush(self) -> None:
        """Flush to the OS and to the disk."""
        self._f.flush()
        os.fsync(self._f.fileno())
        self._last_flush = time.monotonic()

    def close(self) -> None:
        if not self._f.closed:
            self.flush()
            self._f.close()

    def __enter__(self) -> AngleCsvWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_angle_csv(path: str | os.PathLike, t_s: np.ndarray, angles_deg: np.ndarray) -> Path:
    """Write a whole table at once; returns the path actually written."""
    with AngleCsvWriter(path) as w:
        for t, row in zip(t_s, angles_deg, strict=True):
            w.write(float(t), row)
        return w.path


def read_angle_csv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read an angle CSV (ours or a ``truth.csv``).

    Returns:
        (t_s (N,), angles_deg (N, 18)) with empty cells as NaN; extra columns are ignored.

    Raises:
        AngleFileError: missing file, missing columns or unparsable rows.
    """
    p = Path(path)
    if not p.is_file():
        raise AngleFileError(f"{p}: no such file")
    with open(p, encoding="utf-8") as f:
        header = f.readline().rstrip("\r\n").split(",")
    missing = [c for c in TABLE_COLUMNS if c not in header]
    if missing:
        raise AngleFileError(
            f"{p}: not an angle table, missing columns {', '.join(missing[:3])}"
            f"{' ...' if len(missing) > 3 else ''} (expected header 'time_s,hip_flexion_r,...')"
        )
    idx = [header.index(c) for c in TABLE_COLUMNS]
    try:
        with warnings.catch_warnings():  # a partial last row (power cut) is expected and skipped
            warnings.simplefilter("ignore", np.exceptions.VisibleDeprecationWarning)
            warnings.simplefilter("ignore", UserWarning)
            data = np.genfromtxt(p, delimiter=",", skip_header=1, usecols=idx, dtype=float,
                                 invalid_raise=False, ndmin=2)
    except ValueError as exc:
        raise AngleFileError(f"{p}: cannot parse rows ({exc})") from exc
    data = data[np.isfinite(data[:, 0])] if data.size else np.empty((0, len(TABLE_COLUMNS)))
    return data[:, 0], data[:, 1:]


__all__ = ["ANGLE_COLUMNS", "AngleCsvWriter", "AngleFileError", "read_angle_csv", "write_angle_csv"]
