"""Hardware-in-the-loop rig: a capture replayed through ptys into the recorder, then decoded.

:func:`replay_and_record` plays a ``.kcap`` with :class:`~kinestream.replay.Replayer` (Xbus ports
emulate the device side of the configuration conversation, faults as given), records every pty with
:class:`~kinestream.record.Recorder` (which runs the host side of the conversation on every open),
and decodes the recording with :class:`~kinestream.sources.CaptureSource`. The result holds the
recorder's port stats, the replayer's port status, the decoded samples per segment and the
decoder/aligner counters per segment.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

from kinestream.config import BoxConfig, PortConfig
from kinestream.record import Recorder, RecordStats
from kinestream.records import ImuSample
from kinestream.replay import Replayer, ReplayPortStatus
from kinestream.sources import CaptureSource


@dataclass
class RigResult:
    record: RecordStats
    replay: dict[str, ReplayPortStatus]
    samples: dict[str, list[ImuSample]]
    stats: dict[str, dict]
    out: Path


def box_for(replayer: Replayer, missing: tuple[str, ...] = ()) -> BoxConfig:
    """A box whose Xbus ports are the replayer's pty links; ``missing`` segments point at a path that
    never appears (an IMU unplugged from the start)."""
    ports = []
    for p in replayer.players:
        path = str(p.link) if p.name not in missing else str(p.link.parent / f"absent-{p.name}")
        ports.append(PortConfig(p.name, path, "xbus", segment=p.name, output_rate_hz=200))
    return BoxConfig(box_id="rig", ports=ports)


def decode(path: Path) -> tuple[dict[str, list[ImuSample]], dict[str, dict]]:
    src = CaptureSource(path)
    samples: dict[str, list[ImuSample]] = {s: [] for s in src.segments}
    for s in src:
        samples[s.segment].append(s)
    return samples, src.stats


def replay_and_record(capture: Path, workdir: Path, speed: float = 2.0, missing: tuple[str, ...] = (),
                      timeout_s: float = 60.0, **replayer_kwargs) -> RigResult:
    rp = Replayer(capture, workdir / "pty", speed=speed, **replayer_kwargs)
    out = workdir / "rec.kcap"
    with rp:
        recorder = Recorder(box_for(rp, missing), out, backoff_min_s=0.2, backoff_max_s=0.5,
                            connect_timeout_s=3.0)
        stop = threading.Event()
        result: dict = {}

        def run() -> None:
            try:
                result["stats"] = recorder.run(stop=stop)
            except BaseException as exc:  # noqa: BLE001 - re-raised below
                result["error"] = exc

        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(s.state == "done" for s in rp.status() if s.name not in missing):
                break
            time.sleep(0.05)
        else:
            raise AssertionError(f"replay did not finish in {timeout_s} s: {rp.status()}")
        stop.set()
        thread.join(15)
        replay = {s.name: s for s in rp.status()}
    if "error" in result:
        raise result["error"]
    samples, stats = decode(out)
    return RigResult(result["stats"], replay, samples, stats, out)
