"""Write a simulation to disk in the reference-recording layout, and read its truth back.

A folder holds:

* ``recording.kcap``: the capture (protocols.md §3), Xbus one port per segment or khub on one port;
* ``truth.csv``: ``time_s`` + the 18 angles (degrees) at the pelvis sample times;
* ``meta.json``: subject, mounts, seeds, events, clocks, sensor errors and applied wire faults
  (for information and for tests; an estimator must not read it);
* ``truth_imu.npz``: per-sample truth for component tests (see :func:`read_truth`).

Output is byte-identical for the same arguments: no wall-clock time is written anywhere, and the
``.npz`` is written with fixed zip timestamps.
"""

from __future__ import annotations

import io
import json
import logging
import os
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from kinestream.angles_file import write_angle_csv
from kinestream.capture import CaptureWriter
from kinestream.conventions import SEGMENTS
from kinestream.drivers import xbus
from kinestream.records import SampleFlag
from kinestream.sim.simulator import SimResult, SimulationError, Truth, _seq
from kinestream.sim.wire import (
    EMIT_DELAY_S,
    KHUB_BAUD,
    XBUS_BAUD,
    FaultSpec,
    HostClock,
    PortStream,
    khub_frames,
    serialise,
    xbus_messages,
)

log = logging.getLogger(__name__)

FILES = ("recording.kcap", "truth.csv", "meta.json", "truth_imu.npz")
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def _device_id(seed: int, subject_seed: int, i: int) -> int:
    rng = np.random.default_rng(_seq(seed, subject_seed, 6, i))
    return 0x01000000 | int(rng.integers(0, 0x00FFFFFF))  # MTi-1-like id range


def encode_ports(
    result: SimResult, faults: FaultSpec | None = None, float64: bool = False,
    progress: Callable[[float, str], None] | None = None,
) -> tuple[list[dict], list[PortStream], HostClock]:
    """Encode a simulation into per-port host reads (manifest entries, streams, host clock)."""
    faults = faults or FaultSpec()
    report = progress or (lambda f, label: None)
    rng = np.random.default_rng(_seq(result.seed, result.subject_seed, 5))
    host = HostClock(int(rng.integers(10**11, 10**13)), float(rng.uniform(-20.0, 20.0)))
    t_end = result.duration_s
    silent_port, silent = None, None
    if faults.silent_s > 0:
        start = float(rng.uniform(0.3, 0.6) * t_end)
        silent = (start, start + faults.silent_s)
        silent_port = int(rng.integers(1, len(SEGMENTS))) if result.protocol == "xbus" else 0
    ports, streams = [], []
    if result.protocol == "xbus":
        for i, seg in enumerate(SEGMENTS):
            report(i / len(SEGMENTS), f"encode {seg}")
            d, clk = result.segments[seg], result.clocks[seg]
            n = d.seq - clk.counter_origin
            stf = clk.tick_origin + clk.ticks(n)
            msgs = [xbus.encode_message(xbus.MID_DEVICE_ID, _device_id(result.seed, result.subject_seed, i)
                                        .to_bytes(4, "big"))]
            msgs += xbus_messages(d.seq, stf, d.acc_m_s2, d.gyr_rad_s, d.clip, float64)
            emit = np.concatenate([[d.t_s[0] + EMIT_DELAY_S / 2], d.t_s + EMIT_DELAY_S])
            port_rng = np.random.default_rng(_seq(result.seed, result.subject_seed, 7, i))
            ps = serialise(i, msgs, emit, XBUS_BAUD, host, port_rng, faults, t_end,
                           silent if i == silent_port else None)
            ps.messages -= 1  # the DeviceID message is not a sample
            streams.append(ps)
            ports.append({"index": i, "segment": seg, "protocol": "xbus", "baud": XBUS_BAUD,
                          "device_id": f"0x{_device_id(result.seed, result.subject_seed, i):08X}"})
    else:
        if float64:
            raise SimulationError("float64 samples exist only on Xbus; drop float64 or use protocol 'xbus'")
        report(0.0, "encode hub")
        cols = [(k, result.segments[seg], result.clocks[seg]) for k, seg in enumerate(SEGMENTS)]
        t = np.concatenate([d.t_s for _, d, _ in cols])
        sensor = np.concatenate([np.full(len(d.t_s), k) for k, d, _ in cols])
        seq = np.concatenate([d.seq for _, d, _ in cols])
        hub_us = np.concatenate([c.tick_origin + c.ticks(d.seq - c.counter_origin) for _, d, c in cols])
        acc = np.concatenate([d.acc_m_s2 for _, d, _ in cols])
        gyr = np.concatenate([d.gyr_rad_s for _, d, _ in cols])
        clip = np.concatenate([d.clip for _, d, _ in cols])
        order = np.lexsort((sensor, t))
        msgs = khub_frames(sensor[order], seq[order], hub_us[order], acc[order], gyr[order], clip[order])
        port_rng = np.random.default_rng(_seq(result.seed, result.subject_seed, 7, 0))
        ps = serialise(0, msgs, t[order] + EMIT_DELAY_S, KHUB_BAUD, host, port_rng, faults, t_end, silent)
        streams.append(ps)
        ports.append({"index": 0, "protocol": "khub", "baud": KHUB_BAUD,
                      "sensors": {str(k): seg for k, seg in enumerate(SEGMENTS)}})
    report(1.0, "encoded")
    return ports, streams, host


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """A .npz archive with fixed timestamps (np.savez stamps the current time)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def truth_arrays(result: SimResult) -> dict[str, np.ndarray]:
    """Flat name -> array view of the truth (the keys of ``truth_imu.npz``)."""
    tr = result.truth
    out: dict[str, np.ndarray] = {"t_s": tr.t_s, "angles_deg": tr.angles_deg}
    for seg in SEGMENTS:
        d = result.segments[seg]
        out[f"segment_q__{seg}"] = tr.segment_q[seg]
        out[f"imu_t_s__{seg}"] = d.t_s
        out[f"imu_q__{seg}"] = tr.imu_q[seg]
        out[f"imu_p_m__{seg}"] = tr.imu_p_m[seg]
        out[f"acc_true_m_s2__{seg}"] = tr.acc_true_m_s2[seg]
        out[f"gyr_true_rad_s__{seg}"] = tr.gyr_true_rad_s[seg]
        out[f"acc_bias_m_s2__{seg}"] = tr.acc_bias_m_s2[seg]
        out[f"gyr_bias_rad_s__{seg}"] = tr.gyr_bias_rad_s[seg]
    for key, c in tr.joint_centres_m.items():
        out[f"joint_centre_m__{key}"] = c
    for key, v in tr.imu_to_joint_m.items():
        out[f"imu_to_joint_m__{key.replace('/', '__')}"] = v
    for key, v in tr.hinge_axis.items():
        out[f"hinge_axis__{key.replace('/', '__')}"] = v
    return out


def read_truth(path: str | os.PathLike) -> tuple[Truth, dict[str, np.ndarray]]:
    """Read ``truth_imu.npz`` (a file or its folder) back into a :class:`Truth`.

    Returns:
        (truth, imu_t_s) where ``imu_t_s[seg]`` are the sample times (pelvis clock, s) of the
        per-IMU arrays ``imu_q``, ``imu_p_m``, ``acc_true_m_s2``, ... of that segment.
    """
    p = Path(path)
    p = p / "truth_imu.npz" if p.is_dir() else p
    if not p.is_file():
        raise SimulationError(f"{p}: no such truth file (write one with 'kinestream simulate')")
    with np.load(p, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    tr = Truth(a["t_s"], a["angles_deg"], {}, {})
    times = {}
    for name, arr in a.items():
        if "__" not in name:
            continue
        field_name, key = name.split("__", 1)
        key = key.replace("__", "/")
        if field_name == "imu_t_s":
            times[key] = arr
        elif field_name == "joint_centre_m":
            tr.joint_centres_m[key] = arr
        else:
            getattr(tr, field_name)[key] = arr
    return tr, times


def to_recording(result: SimResult):
    """The simulated samples as a :class:`kinestream.sources.Recording`, without a capture file.

    Values are float64 (not rounded to float32 as on the wire), ``t_s`` is the true pelvis-clock time
    (perfect clock alignment), ``seq`` and ``t_device_s`` count from each device's first sample as
    the drivers do (khub: hub clock from the first pelvis sample), ``flags`` carries SATURATED.
    Wrap it in :class:`kinestream.sources.ArraySource` to iterate merged samples.
    """
    from kinestream.sources import Recording
    from kinestream.sources import SegmentData as SourceSegment

    segments = {}
    for seg in SEGMENTS:
        d = result.segments[seg]
        origin = d.t_device_s[0] if result.protocol == "xbus" else 0.0
        flags = np.where(d.clip != 0, int(SampleFlag.SATURATED), 0).astype(np.int64)
        segments[seg] = SourceSegment(
            t_s=d.t_s.copy(), acc_m_s2=d.acc_m_s2.copy(), gyr_rad_s=d.gyr_rad_s.copy(), flags=flags,
            seq=d.seq - d.seq[0], t_device_s=d.t_device_s - origin,
        )
    stats = {seg: {"samples": len(segments[seg].t_s), "simulated": True} for seg in SEGMENTS}
    return Recording(segments=segments, stats=stats, path=None, meta={"simulated": result.meta()})


def check_outdir(outdir: str | os.PathLike, overwrite: bool = False) -> list[str]:
    """Raise :class:`SimulationError` unless ``outdir`` can take a recording; returns the
    recording files already there (which ``overwrite`` allows replacing)."""
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise SimulationError(f"{out}: exists and is not a folder; choose another output folder")
    existing = [f for f in FILES if (out / f).exists()]
    if existing and not overwrite:
        raise SimulationError(
            f"{out}: already holds {', '.join(existing)}; choose a new folder or pass --overwrite"
        )
    return existing


def write_recording(
    result: SimResult,
    outdir: str | os.PathLike,
    protocol: str | None = None,
    faults: FaultSpec | str | None = None,
    float64: bool = False,
    overwrite: bool = False,
    progress: Callable[[float, str], None] | None = None,
) -> Path:
    """Write ``result`` as a recording folder (see the module docstring); returns the folder.

    Args:
        result: from :func:`~kinestream.sim.simulate`.
        outdir: folder to create or fill.
        protocol: must equal ``result.protocol`` when given (the clock model depends on it).
        faults: wire faults (:class:`FaultSpec` or its ``--faults`` text); None = clean.
        float64: Xbus samples as float64 (exact values) instead of float32.
        overwrite: replace existing recording files in ``outdir`` instead of refusing.
        progress: optional callback(fraction 0..1, label).

    Raises:
        SimulationError: protocol mismatch, or ``outdir`` already holds a recording and
            ``overwrite`` is False.
    """
    if protocol is not None and protocol != result.protocol:
        raise SimulationError(
            f"the simulation was made for protocol {result.protocol!r}, not {protocol!r}: pass "
            f"protocol={protocol!r} to simulate() (hub and per-device clocks differ)"
        )
    if isinstance(faults, str) or faults is None:
        faults = FaultSpec.parse(faults)
    out = Path(outdir)
    existing = check_outdir(out, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    for f in existing:
        (out / f).unlink()
    report = progress or (lambda f, label: None)

    ports, streams, host = encode_ports(result, faults, float64, lambda f, s: report(0.7 * f, s))
    report(0.7, "capture")
    manifest = {
        "software": "kinestream-simulate",
        "simulated": {"kind": result.kind, "seed": result.seed, "subject_seed": result.subject_seed,
                      "rate_hz": result.rate_hz},
    }
    # all reads of all ports in host-time order (ties: port order)
    host_ns = np.concatenate([ps.host_ns for ps in streams])
    port_of = np.concatenate([np.full(len(ps.host_ns), k) for k, ps in enumerate(streams)])
    local = np.concatenate([np.arange(len(ps.host_ns)) for ps in streams])
    order = np.lexsort((port_of, host_ns))
    with CaptureWriter(out / "recording.kcap", ports, extra_manifest=manifest, flush_s=3600.0) as w:
        for j in order:
            ps = streams[port_of[j]]
            w.write(int(host_ns[j]), ps.index, ps.chunks[local[j]])
    report(0.8, "truth")
    write_angle_csv(out / "truth.csv", result.truth.t_s, result.truth.angles_deg)
    meta = result.meta()
    meta["float64"] = float64
    meta["host_clock"] = {"origin_ns": host.origin_ns, "drift_ppm": host.drift_ppm}
    meta["faults"] = faults.as_dict()
    meta["applied_faults"] = {str(ps.index): ps.faults for ps in streams}
    meta["messages_per_port"] = {str(ps.index): ps.messages for ps in streams}
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
    (out / "truth_imu.npz").write_bytes(_npz_bytes(truth_arrays(result)))
    report(1.0, "written")
    log.info("wrote %s (%s, %d port(s), %d reads)", out, result.protocol, len(ports), len(host_ns))
    return out


__all__ = [
    "FILES", "check_outdir", "encode_ports", "read_truth", "to_recording", "truth_arrays", "write_recording",
]
