"""Importers for recordings made with other systems: APDM Opal ``.h5`` and Xsens MT Manager text.

Both return a :class:`kinestream.sources.Recording` on the output time base (s since the first
pelvis sample; both systems already stamp every sensor on one synchronised clock, so no drift fit is
needed). Use them through :func:`kinestream.sources.open_recording` / ``load_recording``.

Segment names come from a map; the defaults below cover the usual sensor labels, and a
``segment_map`` passed by the caller (device id, sensor label or file stem -> segment) is looked up
first. Sensors that map to no segment are skipped (logged). Files without gyroscope data are
rejected with a :class:`~kinestream.errors.RecordingError`: the fusion stage needs angular rate.
"""

from __future__ import annotations

import logging
import math
import os
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from kinestream.conventions import SEGMENTS
from kinestream.errors import RecordingError
from kinestream.records import SampleFlag
from kinestream.sources import Recording, SegmentData

log = logging.getLogger(__name__)

#: Default sensor label -> segment (labels compared lower-case, spaces/underscores/dashes ignored).
DEFAULT_LABELS: dict[str, str] = {
    "sacrum": "pelvis", "lumbar": "pelvis", "pelvis": "pelvis", "lowerback": "pelvis", "hip": "pelvis",
    "rightthigh": "thigh_r", "rightupperleg": "thigh_r", "femurr": "thigh_r", "thighr": "thigh_r",
    "leftthigh": "thigh_l", "leftupperleg": "thigh_l", "femurl": "thigh_l", "thighl": "thigh_l",
    "righttibia": "shank_r", "rightshank": "shank_r", "rightlowerleg": "shank_r", "tibiar": "shank_r",
    "shankr": "shank_r",
    "lefttibia": "shank_l", "leftshank": "shank_l", "leftlowerleg": "shank_l", "tibial": "shank_l",
    "shankl": "shank_l",
    "rightfoot": "foot_r", "calcnr": "foot_r", "footr": "foot_r",
    "leftfoot": "foot_l", "calcnl": "foot_l", "footl": "foot_l",
}


def _norm(label: str) -> str:
    label = label.strip().strip("\0").lower()
    label = re.sub(r"_imu$", "", label)
    return re.sub(r"[\s_\-]+", "", label)


def _lookup(keys: list[str], segment_map: dict[str, str] | None) -> str | None:
    """Segment for the first key found in the caller's map (exact or normalised), then the defaults."""
    if segment_map:
        norm_map = {_norm(k): v for k, v in segment_map.items()}
        for k in keys:
            if k in segment_map:
                return segment_map[k]
            if _norm(k) in norm_map:
                return norm_map[_norm(k)]
    for k in keys:
        seg = DEFAULT_LABELS.get(_norm(k))
        if seg is not None:
            return seg
        if k in SEGMENTS:
            return k
    return None


def _segment_data(t_s: np.ndarray, acc: np.ndarray, gyr: np.ndarray, seq: np.ndarray,
                  t_device_s: np.ndarray, gap_steps: np.ndarray) -> tuple[SegmentData, dict]:
    """Build SegmentData + counters; ``gap_steps[i]`` = samples lost just before sample i."""
    flags = np.zeros(len(t_s), dtype=np.int64)
    bad = ~(np.isfinite(acc).all(axis=1) & np.isfinite(gyr).all(axis=1))
    flags[bad] |= int(SampleFlag.INVALID)
    flags[gap_steps > 0] |= int(SampleFlag.GAP_BEFORE)
    data = SegmentData(t_s=t_s, acc_m_s2=acc, gyr_rad_s=gyr, flags=flags, seq=seq, t_device_s=t_device_s)
    stats = {
        "samples": int(len(t_s)),
        "dropped_bytes": 0,
        "bad_checksums": 0,
        "counter_gaps": int(gap_steps.sum()),
        "gap_events": int((gap_steps > 0).sum()),
        "invalid": int(bad.sum()),
    }
    return data, stats


def _check_unique(found: dict[str, str], seg: str, source: str, path: Path) -> None:
    if seg in found:
        raise RecordingError(
            f"{path}: sensors {found[seg]!r} and {source!r} both map to segment {seg!r}; "
            "pass a segment_map that tells them apart"
        )
    found[seg] = source


def _origin(first_times: dict[str, float], path: Path) -> float:
    if "pelvis" in first_times:
        return first_times["pelvis"]
    log.warning("%s: no pelvis sensor; times start at the earliest first sample", path)
    return min(first_times.values())


# ---------------------------------------------------------------------------------------------
# APDM Opal HDF5 (file format version 5)


def _attr_str(value) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace").strip("\0").strip()
    if isinstance(value, np.ndarray):
        return _attr_str(value.flat[0]) if value.size else ""
    return str(value).strip("\0").strip()


def _format_version(f) -> float | None:
    attrs = f.attrs
    for key in ("FileFormatVersion", "File Format Version", "FileVersion"):
        if key in attrs:
            return float(np.asarray(attrs[key]).ravel()[0])
    keys = list(attrs.keys())
    if not keys:
        return None
    try:
        return float(np.asarray(attrs[keys[0]]).ravel()[0])
    except (TypeError, ValueError):
        return None


def read_apdm_h5(path: str | os.PathLike, segment_map: dict[str, str] | None = None) -> Recording:
    """Import an APDM Opal recording (HDF5 file format version 5, layout in model.md §7).

    Per sensor ``/Sensors/<id>/``: ``Accelerometer`` (N, 3) m/s², ``Gyroscope`` (N, 3) rad/s, ``Time``
    (N,) Unix µs on the common (hardware-synchronised) clock, ``Configuration`` attribute ``Label 0``.
    The segment comes from ``segment_map`` (sensor id or label -> segment), then :data:`DEFAULT_LABELS`.
    """
    import h5py

    p = Path(path)
    try:
        f = h5py.File(p, "r")
    except FileNotFoundError:
        raise RecordingError(f"{p}: no such file") from None
    except OSError as exc:
        raise RecordingError(f"{p}: not a readable HDF5 file ({exc})") from None
    with f:
        version = _format_version(f)
        if version != 5.0:
            raise RecordingError(
                f"{p}: APDM file format version {version} is not supported (only version 5)"
            )
        if "Sensors" not in f:
            raise RecordingError(f"{p}: no /Sensors group; is this an APDM Opal recording?")
        found: dict[str, str] = {}
        raw: dict[str, tuple] = {}
        skipped = []
        for sid, grp in f["Sensors"].items():
            label = ""
            if "Configuration" in grp and "Label 0" in grp["Configuration"].attrs:
                label = _attr_str(grp["Configuration"].attrs["Label 0"])
            seg = _lookup([sid, label], segment_map)
            if seg is None:
                skipped.append(f"{sid} ({label or 'no label'})")
                continue
            for name in ("Accelerometer", "Time"):
                if name not in grp:
                    raise RecordingError(f"{p}: sensor {sid} ({label}) has no {name} dataset")
            if "Gyroscope" not in grp:
                raise RecordingError(
                    f"{p}: sensor {sid} ({label}) has no Gyroscope data; kinestream needs angular rate"
                )
            _check_unique(found, seg, f"{sid} ({label})", p)
            acc = np.asarray(grp["Accelerometer"][()], dtype=float)
            gyr = np.asarray(grp["Gyroscope"][()], dtype=float)
            t_us = np.asarray(grp["Time"][()]).astype(np.float64)
            if acc.ndim != 2 or acc.shape[1] != 3 or gyr.shape != acc.shape or t_us.shape != (len(acc),):
                raise RecordingError(
                    f"{p}: sensor {sid} ({label}): Accelerometer {acc.shape}, Gyroscope {gyr.shape} and "
                    f"Time {t_us.shape} do not match (expected N x 3, N x 3, N)"
                )
            if len(t_us) == 0:
                log.warning("%s: sensor %s (%s) is empty; skipped", p, sid, label)
                del found[seg]
                continue
            raw[seg] = (sid, label, t_us, acc, gyr)
        if skipped:
            log.info("%s: sensors not mapped to a segment, skipped: %s", p, ", ".join(skipped))
        if not raw:
            raise RecordingError(
                f"{p}: no sensor maps to a segment (labels: {', '.join(skipped) or 'none'}); "
                "pass segment_map={'<label or id>': 'pelvis', ...}"
            )
        attrs = {k: _attr_str(v) for k, v in f.attrs.items()}
    t0_us = _origin({seg: float(v[2][0]) for seg, v in raw.items()}, p)
    segments, stats = {}, {}
    for seg in sorted(raw, key=lambda s: SEGMENTS.index(s) if s in SEGMENTS else len(SEGMENTS)):
        sid, label, t_us, acc, gyr = raw[seg]
        dt = np.diff(t_us)
        period = float(np.median(dt)) if len(dt) else math.nan
        steps = np.rint(dt / period).astype(np.int64) if len(dt) else np.zeros(0, dtype=np.int64)
        steps = np.maximum(steps, 1)
        seq = np.concatenate([[0], np.cumsum(steps)])
        gaps = np.concatenate([[0], steps - 1])
        data, st = _segment_data((t_us - t0_us) * 1e-6, acc, gyr, seq, (t_us - t_us[0]) * 1e-6, gaps)
        st.update({"sensor": sid, "label": label, "rate_hz": 1e6 / period if period > 0 else math.nan,
                   "duplicates": 0})
        segments[seg], stats[seg] = data, st
    return Recording(segments=segments, stats=stats, path=p, meta={"format": "apdm-h5/5", "attrs": attrs})


# ---------------------------------------------------------------------------------------------
# Xsens MT Manager text export

_RATE_RE = re.compile(r"(?:update|sample)\s*rate\s*:\s*([0-9.]+)\s*hz", re.IGNORECASE)
_DEVICE_RE = re.compile(r"_([0-9A-Fa-f]{8})$")


def _opensense_map(folder: Path) -> dict[str, str]:
    """Device id -> OpenSim model name from an OpenSense ``*Mappings*.xml`` in the folder, if any."""
    out: dict[str, str] = {}
    for xml in sorted(folder.glob("*.xml")):
        try:
            root = ET.parse(xml).getroot()
        except ET.ParseError:
            continue
        for sensor in root.iter("ExperimentalSensor"):
            name = (sensor.get("name") or "").lstrip("_")
            model = sensor.findtext("name_in_model")
            if name and model:
                out[name.upper()] = model.strip()
    return out


def _read_mt_text(path: Path) -> tuple[dict[str, str], list[str], np.ndarray]:
    """Header facts (rate), column names and the numeric table (NaN for empty cells)."""
    header: dict[str, str] = {}
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc.strerror})") from None
    i = 0
    while i < len(lines) and (lines[i].startswith("//") or not lines[i].strip()):
        m = _RATE_RE.search(lines[i])
        if m:
            header["rate_hz"] = m.group(1)
        i += 1
    if i >= len(lines):
        raise RecordingError(f"{path}: no column header line found (expected an MT Manager text export)")
    columns = [c.strip() for c in lines[i].split("\t")]
    while columns and not columns[-1]:
        columns.pop()
    rows = []
    for lineno, line in enumerate(lines[i + 1 :], start=i + 2):
        if not line.strip() or line.startswith("//"):
            continue
        cells = line.split("\t")
        row = []
        for c in cells[: len(columns)]:
            c = c.strip()
            try:
                row.append(float(c) if c else math.nan)
            except ValueError:
                raise RecordingError(f"{path}:{lineno}: cell {c!r} is not a number") from None
        row += [math.nan] * (len(columns) - len(row))
        rows.append(row)
    table = np.asarray(rows, dtype=float).reshape(-1, len(columns))
    return header, columns, table


def _mt_files(p: Path) -> list[Path]:
    if p.is_dir():
        files = sorted(x for x in p.glob("*.txt") if x.is_file())
        if not files:
            raise RecordingError(f"{p}: folder holds no MT Manager .txt exports")
        return files
    if not p.exists():
        raise RecordingError(f"{p}: no such file or folder")
    return [p]


def read_mtmanager(
    path: str | os.PathLike,
    segment_map: dict[str, str] | None = None,
    rate_hz: float | None = None,
) -> Recording:
    """Import Xsens MT Manager text exports (one ``.txt`` per device, or a folder of them).

    Tab-separated, ``//`` comment lines first (``Update Rate: 100.0Hz`` / ``Sample rate: 120.0Hz``), then
    a header with ``PacketCounter`` (or ``Counter``), ``Acc_X..Z`` (m/s²) and ``Gyr_X..Z`` (rad/s).
    Devices of one export share the PacketCounter (Awinda/MTw synchronised), so time is
    ``t_s = (counter - first pelvis counter) / rate`` with the u16 counter unwrapped; counter steps > 1
    are gaps, repeated counters are dropped as duplicates.

    Segment per file: ``segment_map`` looked up with the device id (file name suffix, e.g.
    ``00B421AF``), then the file stem; then an OpenSense ``*.xml`` sensor mapping in the same folder;
    then :data:`DEFAULT_LABELS` on the stem's words. Unmapped files are skipped (logged).

    Args:
        rate_hz: sample rate, overriding the header (required when the header has none).
    """
    p = Path(path)
    files = _mt_files(p)
    opensense = _opensense_map(files[0].parent)
    found: dict[str, str] = {}
    parsed = {}
    skipped = []
    for f in files:
        m = _DEVICE_RE.search(f.stem)
        device = m.group(1).upper() if m else None
        keys = [k for k in (device, f.stem) if k]
        if device and device in opensense:
            keys.append(opensense[device])
        keys += re.split(r"[_\-\s]+", f.stem)[-1:]  # e.g. "..._upperLeg" -> "upperLeg"
        seg = _lookup(keys, segment_map)
        if seg is None:
            skipped.append(f.name)
            continue
        header, columns, table = _read_mt_text(f)
        col = {name: i for i, name in enumerate(columns)}
        counter_col = next((c for c in ("PacketCounter", "Counter") if c in col), None)
        if counter_col is None:
            raise RecordingError(f"{f}: no PacketCounter or Counter column; cannot time the samples")
        if not all(f"Acc_{a}" in col for a in "XYZ"):
            raise RecordingError(f"{f}: no Acc_X/Acc_Y/Acc_Z columns (export calibrated acceleration)")
        if not all(f"Gyr_{a}" in col for a in "XYZ"):
            raise RecordingError(
                f"{f}: no Gyr_X/Gyr_Y/Gyr_Z columns; this export has no gyroscope data, which kinestream "
                "needs (re-export with 'Rate of turn' enabled)"
            )
        rate = rate_hz if rate_hz is not None else float(header["rate_hz"]) if "rate_hz" in header else None
        if rate is None or not rate > 0:
            raise RecordingError(f"{f}: no sample rate in the header; pass rate_hz")
        _check_unique(found, seg, f.name, p)
        parsed[seg] = (f, device, rate, table, col, counter_col)
    if skipped:
        log.info("%s: files not mapped to a segment, skipped: %s", p, ", ".join(skipped))
    if not parsed:
        raise RecordingError(
            f"{p}: no file maps to a segment ({', '.join(skipped)}); pass segment_map="
            "{'<device id or file stem>': 'thigh_r', ...}"
        )
    rates = {v[2] for v in parsed.values()}
    if len(rates) > 1:
        raise RecordingError(
            f"{p}: files have different sample rates {sorted(rates)}; export them at one rate"
        )
    rate = rates.pop()
    unwrapped, stats = {}, {}
    for seg, (f, device, _rate, table, col, counter_col) in parsed.items():
        raw = table[:, col[counter_col]]
        ok = np.isfinite(raw)
        if not ok.all():
            log.warning("%s: %d rows without a counter skipped", f, int((~ok).sum()))
        table = table[ok]
        raw = raw[ok].astype(np.int64)
        modulus = 65536 if counter_col == "PacketCounter" or raw.max(initial=0) < 65536 else None
        steps = np.diff(raw)
        if modulus:
            steps = np.where(steps < -modulus // 2, steps + modulus, steps)
        counter = np.concatenate([[raw[0]], raw[0] + np.cumsum(steps)]) if len(raw) else raw
        keep = np.concatenate([[True], np.diff(counter) > 0]) if len(counter) else np.zeros(0, bool)
        dups = int((~keep).sum())
        if dups:
            log.info("%s: %d repeated or stale counters dropped", f, dups)
            table, counter = table[keep], counter[keep]
            counter = np.maximum.accumulate(counter)
        unwrapped[seg] = (f, device, table, col, counter, dups)
    c0 = _origin({seg: float(v[4][0]) for seg, v in unwrapped.items() if len(v[4])}, p)
    segments = {}
    for seg in sorted(unwrapped, key=lambda s: SEGMENTS.index(s) if s in SEGMENTS else len(SEGMENTS)):
        f, device, table, col, counter, dups = unwrapped[seg]
        acc = table[:, [col["Acc_X"], col["Acc_Y"], col["Acc_Z"]]]
        gyr = table[:, [col["Gyr_X"], col["Gyr_Y"], col["Gyr_Z"]]]
        gaps = np.concatenate([[0], np.diff(counter) - 1]) if len(counter) else counter
        data, st = _segment_data((counter - c0) / rate, acc, gyr, counter - counter[0],
                                 (counter - counter[0]) / rate, gaps)
        st.update({"file": f.name, "device_id": device, "rate_hz": rate, "duplicates": dups})
        segments[seg], stats[seg] = data, st
    return Recording(segments=segments, stats=stats, path=p, meta={"format": "mtmanager-text",
                                                                  "rate_hz": rate})
