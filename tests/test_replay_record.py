"""Replay shared recordings through ptys into the recorder: byte-exact streams, unplug, faults, CLI."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from kinestream.capture import CaptureReader
from kinestream.config import BoxConfig, PortConfig
from kinestream.drivers.khub import KhubParser
from kinestream.drivers.serial_port import PortReader, PortSpec
from kinestream.drivers.xbus import MID_MTDATA2, MID_WAKEUP, XbusParser, encode_message
from kinestream.drivers.xbus_device import configure_device
from kinestream.errors import RecordingError
from kinestream.record import Recorder
from kinestream.replay import Drop, Pacer, Replayer, ReplayError, Unplug, paced

pytestmark = pytest.mark.shared


def _kcap(recordings_dir: Path, name: str) -> Path:
    return recordings_dir / name / "recording.kcap"


def _box(replayer: Replayer, names: list[str] | None = None) -> BoxConfig:
    ports = []
    for p in replayer.players:
        if names is not None and p.name not in names:
            continue
        if p.protocol == "xbus":
            ports.append(PortConfig(p.name, str(p.link), "xbus", segment=p.name, output_rate_hz=200))
        else:
            sensors = {int(k): v for k, v in p.entry["sensors"].items()}
            ports.append(PortConfig(p.name, str(p.link), "khub", sensors=sensors))
    return BoxConfig(box_id="test", ports=ports)


class RecorderThread:
    def __init__(self, recorder: Recorder) -> None:
        self.recorder = recorder
        self.stop = threading.Event()
        self.result = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.result = self.recorder.run(stop=self.stop)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the test thread
            self.error = exc

    def finish(self):
        self.stop.set()
        self.thread.join(10)
        if self.error is not None:
            raise self.error
        return self.result


def _wait_done(replayer: Replayer, names: list[str], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if all(s.state == "done" for s in replayer.status() if s.name in names):
            return
        time.sleep(0.02)
    raise AssertionError(f"replay not done: {replayer.status()}")


def _streams(path: Path) -> tuple[dict, dict[int, bytes], dict[int, list[int]]]:
    reader = CaptureReader(path)
    data: dict[int, bytearray] = {p["index"]: bytearray() for p in reader.ports}
    stamps: dict[int, list[int]] = {p["index"]: [] for p in reader.ports}
    for rec in reader:
        data[rec.port] += rec.data
        stamps[rec.port].append(rec.host_ns)
    return reader.manifest, {k: bytes(v) for k, v in data.items()}, stamps


def test_replayed_xbus_capture_records_byte_identical(recordings_dir, tmp_path):
    rp = Replayer(_kcap(recordings_dir, "s01-treadmill"), tmp_path / "pty", speed=5, duration_s=5.0)
    with rp:
        out = tmp_path / "rec.kcap"
        rec = RecorderThread(Recorder(_box(rp), out))
        _wait_done(rp, list(rp.links), 15)
        final = rec.finish()
        status = {s.name: s for s in rp.status()}
    manifest, streams, stamps = _streams(out)
    assert len(manifest["ports"]) == 7 and manifest["configured"] is True
    for entry in manifest["ports"]:
        name = entry["segment"]
        original = rp.original_stream(name)
        assert len(original) > 25_000  # 5 s of 200 Hz MTData2 per port
        assert streams[entry["index"]] == original, name
        assert entry["device_id"] == f"0x{0x03800000 + entry['index']:08X}"
        assert stamps[entry["index"]] == sorted(stamps[entry["index"]])
        assert status[name].opens == 1 and status[name].records_skipped == 0
    assert all(p.samples * 54 == len(rp.original_stream(p.name)) for p in final.ports)
    assert all(p.errors == 0 and p.dropped_bytes == 0 for p in final.ports)


def test_replayed_khub_capture_records_byte_identical(recordings_dir, tmp_path):
    rp = Replayer(_kcap(recordings_dir, "s02-treadmill"), tmp_path / "pty", speed=5, duration_s=5.0)
    with rp:
        assert list(rp.links) == ["hub0"]
        out = tmp_path / "rec.kcap"
        rec = RecorderThread(Recorder(_box(rp), out))
        _wait_done(rp, ["hub0"], 15)
        final = rec.finish()
    manifest, streams, stamps = _streams(out)
    assert manifest["ports"][0]["sensors"]["0"] == "pelvis"
    # Played with the recorded timing / speed: 5 s of capture in about 1 s.
    span_s = (stamps[0][-1] - stamps[0][0]) * 1e-9
    assert 0.85 <= span_s <= 1.3, span_s
    original = rp.original_stream("hub0")
    assert len(original) > 150_000
    assert streams[0] == original
    # 7 sensors at 200 Hz for about 5 s, every frame complete and CRC-valid.
    assert 6500 <= final.ports[0].samples <= 7100 and final.ports[0].dropped_bytes == 0


def test_unplugged_port_reconnects_while_the_others_keep_recording(recordings_dir, tmp_path):
    rp = Replayer(_kcap(recordings_dir, "s01-treadmill"), tmp_path / "pty", speed=2, duration_s=16.0,
                  unplug=[Unplug("thigh_r", at_s=1.0, duration_s=2.0)])
    with rp:
        out = tmp_path / "rec.kcap"
        rec = RecorderThread(Recorder(_box(rp), out, backoff_min_s=0.25, backoff_max_s=0.5))
        _wait_done(rp, list(rp.links), 25)
        final = rec.finish()
        status = {s.name: s for s in rp.status()}
    manifest, streams, stamps = _streams(out)
    index = {e["segment"]: e["index"] for e in manifest["ports"]}
    for name in rp.links:
        if name != "thigh_r":
            assert streams[index[name]] == rp.original_stream(name), name
    # thigh_r: the recording up to the unplug, nothing for the outage, then the stream again.
    original = rp.original_stream("thigh_r")
    got = streams[index["thigh_r"]]
    a = next(i for i, (x, y) in enumerate(zip(got, original, strict=False)) if x != y)
    tail = got[a:]
    b = original.find(tail[:500], a)
    assert b > a and original[b:] == tail
    lost_s = (b - a) / (54 * 200)  # 54-byte messages at 200 Hz
    # 2 s wall at speed 2 = 4 s of capture, plus the reconnect back-off and the conversation.
    assert 3.9 <= lost_s <= 8.0, lost_s
    assert len(tail) > 54 * 200 * 1.0
    msgs = XbusParser().feed(tail)
    assert msgs and all(m.mid == MID_MTDATA2 for m in msgs)  # resumes on a message, no WakeUp recorded
    ts = stamps[index["thigh_r"]]
    gap_s = max(b2 - b1 for b1, b2 in zip(ts, ts[1:], strict=False)) * 1e-9
    assert gap_s >= 2.0
    port = next(p for p in final.ports if p.name == "thigh_r")
    assert port.port.disconnects == 1 and port.port.reconnects == 1 and port.port.connected is False
    assert port.errors == 1
    assert all(p.port.disconnects == 0 for p in final.ports if p.name != "thigh_r")
    assert status["thigh_r"].unplugs == 1 and status["thigh_r"].opens == 2
    assert status["thigh_r"].records_skipped > 0


def test_without_configuration_the_device_streams_after_its_wakeup(recordings_dir, tmp_path):
    rp = Replayer(_kcap(recordings_dir, "s01-treadmill"), tmp_path / "pty", speed=5, duration_s=2.0,
                  wakeup_timeout_s=0.2)
    with rp:
        out = tmp_path / "rec.kcap"
        rec = RecorderThread(Recorder(_box(rp, ["pelvis", "foot_l"]), out, configure=False))
        _wait_done(rp, ["pelvis", "foot_l"], 15)
        rec.finish()
        waiting = {s.name: s.state for s in rp.status()}
    manifest, streams, _ = _streams(out)
    assert manifest["configured"] is False and "device_id" not in manifest["ports"][0]
    for entry in manifest["ports"]:
        assert streams[entry["index"]] == encode_message(MID_WAKEUP) + rp.original_stream(entry["segment"])
    assert waiting["thigh_r"] == "waiting"  # nobody opened it: it never streams


def test_a_host_that_speaks_first_gets_no_wakeup_and_the_whole_stream(recordings_dir, tmp_path):
    rp = Replayer(_kcap(recordings_dir, "s01-treadmill"), tmp_path / "pty", speed=5, duration_s=2.0)
    sessions = []

    def on_open(index, ser):
        sessions.append(configure_device(ser, "pelvis", 200, wakeup_wait_s=0))
        return sessions[-1].leftover

    with rp:
        reader = PortReader([PortSpec("pelvis", str(rp.links["pelvis"]))], on_open=on_open).start()
        try:
            _wait_done(rp, ["pelvis"], 15)
        finally:
            reader.stop()
        got = b"".join(c.data for c in reader.drain())
    assert len(sessions) == 1 and not sessions[0].woke_up
    assert got == rp.original_stream("pelvis")


def test_a_second_recording_reconfigures_the_streaming_device(recordings_dir, tmp_path):
    rp = Replayer(_kcap(recordings_dir, "s01-treadmill"), tmp_path / "pty", speed=2, duration_s=6.0)
    with rp:
        box = _box(rp, ["pelvis"])
        first = RecorderThread(Recorder(box, tmp_path / "a.kcap"))
        time.sleep(1.0)
        first.finish()
        time.sleep(0.3)  # the device keeps measuring while nobody listens
        second = RecorderThread(Recorder(box, tmp_path / "b.kcap"))
        _wait_done(rp, ["pelvis"], 15)
        second.finish()
        st = rp.status()[0]
    original = rp.original_stream("pelvis")
    a = _streams(tmp_path / "a.kcap")[1][0]
    b = _streams(tmp_path / "b.kcap")[1][0]
    assert len(a) > 54 * 200 and original.startswith(a)
    k = original.find(b[:540])
    assert k > len(a) and original[k:] == b
    # GoToConfig arrived mid-stream: the device finished its message first, so the second
    # recording is whole messages from its first byte, without any conversation bytes.
    parser = XbusParser()
    msgs = parser.feed(b)
    assert parser.stats.dropped_bytes == 0 and parser.pending_bytes == 0
    assert len(msgs) == len(b) // 54 and all(m.mid == MID_MTDATA2 for m in msgs)
    assert st.opens == 2 and st.records_skipped > 0


def test_a_range_that_starts_later_begins_with_a_whole_message(recordings_dir, tmp_path):
    xb = Replayer(_kcap(recordings_dir, "s01-treadmill"), tmp_path, start_s=3.0, duration_s=0.5)
    hub = Replayer(_kcap(recordings_dir, "s02-treadmill"), tmp_path, start_s=3.0, duration_s=0.5)
    for name in xb.links:
        parser = XbusParser()
        msgs = parser.feed(xb.original_stream(name))
        assert parser.stats.dropped_bytes == 0 and 90 <= len(msgs) <= 110, name
    parser = KhubParser({i: f"s{i}" for i in range(7)})
    samples = parser.feed(hub.original_stream("hub0"))
    assert parser.stats.dropped_bytes == 0 and 650 <= len(samples) <= 750


def test_dropped_bytes_are_missing_from_the_stream(recordings_dir, tmp_path):
    rp = Replayer(_kcap(recordings_dir, "s02-treadmill"), tmp_path / "pty", speed=5, duration_s=2.0,
                  drop=[Drop("hub0", at_s=0.5, nbytes=300)])
    with rp:
        out = tmp_path / "rec.kcap"
        rec = RecorderThread(Recorder(_box(rp), out))
        _wait_done(rp, ["hub0"], 15)
        final = rec.finish()
        st = rp.status()[0]
    _, streams, _ = _streams(out)
    original = rp.original_stream("hub0")
    got = streams[0]
    assert st.bytes_dropped == 300 and len(got) == len(original) - 300
    a = next(i for i, (x, y) in enumerate(zip(got, original, strict=False)) if x != y)
    assert got == original[:a] + original[a + 300:]
    assert 0.15 * len(original) < a < 0.5 * len(original)  # about 0.5 s into a 2 s stream
    assert final.ports[0].dropped_bytes > 0  # the hub parser noticed the broken frames


def test_loop_restarts_the_capture(recordings_dir, tmp_path):
    rp = Replayer(_kcap(recordings_dir, "s02-treadmill"), tmp_path / "pty", speed=5, duration_s=0.5,
                  loop=True)
    with rp:
        original = rp.original_stream("hub0")
        reader = PortReader([PortSpec("hub0", str(rp.links["hub0"]))]).start()
        try:
            assert reader.wait_connected(3.0)
            time.sleep(0.6)  # 3 s of capture time = several loops of 0.5 s
            status = rp.status()[0]
            got = b"".join(c.data for c in reader.drain())
        finally:
            reader.stop()
    assert status.loops >= 3 and status.state == "streaming"
    assert len(got) > 3 * len(original)
    assert got[: 3 * len(original)] == original * 3


def test_pacing_follows_the_recorded_intervals_scaled_by_speed():
    records = [(int(k * 10e6), bytes([k])) for k in range(21)]  # 0.2 s of records every 10 ms
    t0 = time.monotonic()
    got = [(time.monotonic() - t0, d) for _, d in paced(records, speed=4.0)]
    assert [d for _, d in got] == [d for _, d in records]
    assert 0.045 <= got[-1][0] <= 0.3  # 0.2 s / 4
    assert all(t2 >= t1 for (t1, _), (t2, _) in zip(got, got[1:], strict=False))
    pacer = Pacer([0, 10, 20], speed=1.0, loop=True)
    pacer.start(100.0)
    for _ in range(3):
        pacer.advance()
    assert pacer.index == 0 and pacer.loops == 1
    assert pacer.due_at() == pytest.approx(100.0 + 30e-9)  # one capture length + one interval later
    with pytest.raises(ValueError):
        Pacer([0], speed=0)


def test_fault_for_an_unknown_port_is_refused(recordings_dir, tmp_path):
    with pytest.raises(RecordingError):
        Replayer(_kcap(recordings_dir, "s02-treadmill"), tmp_path, start_s=1e6)
    with pytest.raises(ReplayError, match="fault for unknown port 'knee'; ports are hub0"):
        Replayer(_kcap(recordings_dir, "s02-treadmill"), tmp_path, duration_s=1.0,
                 unplug=[Unplug("knee", 1.0, 1.0)])
    (tmp_path / "hub0").write_text("not a pty")
    rp = Replayer(_kcap(recordings_dir, "s02-treadmill"), tmp_path, duration_s=1.0)
    with pytest.raises(ReplayError, match="hub0: exists and is not a symlink"):
        rp.start()
    rp.stop()
    assert (tmp_path / "hub0").read_text() == "not a pty"


def test_cli_replay_into_cli_record(recordings_dir, tmp_path):
    pty = tmp_path / "pty"
    cfg = tmp_path / "box.toml"
    cfg.write_text(f'box_id = "t"\n[[ports]]\nname = "hub0"\npath = "{pty}/hub0"\nprotocol = "khub"\n'
                   'sensors = { 0 = "pelvis", 1 = "thigh_r", 2 = "thigh_l", 3 = "shank_r", 4 = "shank_l", '
                   '5 = "foot_r", 6 = "foot_l" }\n')
    out = tmp_path / "out.kcap"
    kcap = _kcap(recordings_dir, "s02-treadmill")
    player = subprocess.Popen([sys.executable, "-m", "kinestream", "replay", str(kcap), "--pty", str(pty),
                               "--speed", "4", "--duration", "2"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while not (pty / "hub0").is_symlink() and time.monotonic() < deadline:
            time.sleep(0.05)
        rec = subprocess.Popen([sys.executable, "-m", "kinestream", "record", str(cfg), "-o", str(out)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        p_out, p_err = player.communicate(timeout=30)
        rec.send_signal(signal.SIGTERM)  # stops cleanly: flushes and closes the capture
        r_out, r_err = rec.communicate(timeout=30)
    finally:
        for proc in (player, rec):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert rec.returncode == 0, r_err
    assert r_out.startswith(f"wrote {out}: ") and "samples" in r_out and "Traceback" not in r_err
    assert player.returncode == 0, p_err
    assert p_out.splitlines() == [f"hub0: {pty / 'hub0'}"]
    _, streams, _ = _streams(out)
    assert streams[0] == Replayer(kcap, tmp_path / "unused", duration_s=2.0).original_stream("hub0")
    assert not (pty / "hub0").exists()  # the replayer removed its symlink at the end


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--unplug", "thigh_r:2"], "kinestream: error: --unplug 'thigh_r:2': expected PORT:AT_S:SECONDS"),
        (["--drop", "hub0:x:5"], "kinestream: error: --drop 'hub0:x:5': AT_S and the amount must be numbers"),
    ],
)
def test_cli_replay_bad_fault_is_one_line(recordings_dir, tmp_path, args, expected):
    proc = subprocess.run([sys.executable, "-m", "kinestream", "replay",
                           str(_kcap(recordings_dir, "s02-treadmill")), "--pty", str(tmp_path), *args],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith(expected) and "\n" not in proc.stderr.strip()


def test_cli_replay_missing_capture_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "kinestream", "replay", str(tmp_path / "none.kcap"),
                           "--pty", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == RecordingError.exit_code
    assert proc.stderr.strip() == f"kinestream: error: {tmp_path / 'none.kcap'}: no such file"
