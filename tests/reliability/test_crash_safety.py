"""Crash safety of recordings: kill -9 loses at most the last second, a restart never overwrites,
and a full disk is reported while recording goes on."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from faultgen import sample_index, write_capture
from ptyrig import box_for, decode

from kinestream.capture import CaptureReader, CaptureWriter
from kinestream.conventions import SEGMENTS
from kinestream.record import Recorder
from kinestream.replay import Replayer


def _toml(replayer: Replayer) -> str:
    lines = ['box_id = "crash"']
    for p in replayer.players:
        lines += ["[[ports]]", f'path = "{p.link}"', 'protocol = "xbus"', f'segment = "{p.name}"']
    return "\n".join(lines) + "\n"


def _wait_size(path: Path, nbytes: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and path.stat().st_size >= nbytes:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} did not reach {nbytes} bytes in {timeout_s} s")


def test_kill_9_during_record_loses_at_most_one_second_and_restart_never_overwrites(tmp_path):
    capture = write_capture(tmp_path / "src.kcap", 30.0)
    with Replayer(capture, tmp_path / "pty", speed=1.0) as rp:
        cfg = tmp_path / "box.toml"
        cfg.write_text(_toml(rp))
        out = tmp_path / "session.kcap"
        proc = subprocess.Popen([sys.executable, "-m", "kinestream", "record", str(cfg), "-o", str(out)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            _wait_size(out, 7 * 54 * 200, 30.0)  # about one second of all seven ports on disk
            time.sleep(2.5)
            killed_ns = time.monotonic_ns()
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == -signal.SIGKILL
        before = out.read_bytes()
        # A restart with the same output refuses to touch the file: one line, non-zero exit.
        again = subprocess.run([sys.executable, "-m", "kinestream", "record", str(cfg), "-o", str(out),
                                "--duration", "1"], capture_output=True, text=True, timeout=60)
        assert again.returncode == 2 and "Traceback" not in again.stderr
        assert "file exists" in again.stderr and "never overwritten" in again.stderr
        assert out.read_bytes() == before
    reader = CaptureReader(out)
    records = list(reader)
    assert reader.truncated_bytes < 64 * 1024
    last_ns = max(r.host_ns for r in records)
    assert killed_ns - last_ns < 1_000_000_000, f"lost {(killed_ns - last_ns) / 1e9:.3f} s"
    samples, stats = decode(out)
    for seg in SEGMENTS:
        idx = [sample_index(s.gyr_rad_s) for s in samples[seg]]
        assert len(idx) >= 2.5 * 200 and idx == list(range(idx[0], idx[0] + len(idx))), seg
        assert stats[seg]["bad_checksums"] == 0


class _FullDisk:
    """File-object wrapper that fails with ENOSPC once ``capacity`` bytes were written (and again
    until ``free()`` is called), like a filling disk."""

    def __init__(self, f, capacity: int) -> None:
        self._f = f
        self.capacity = capacity
        self.written = 0

    def free(self, nbytes: int) -> None:
        self.capacity += nbytes

    def write(self, data) -> int:
        room = self.capacity - self.written
        if room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = self._f.write(bytes(data[:room]))
        self.written += n
        return n

    def __getattr__(self, name):
        return getattr(self._f, name)


def _tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    if os.geteuid() != 0:
        return False
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                         capture_output=True)
    return res.returncode == 0


def test_capture_writer_on_a_full_tmpfs_reports_and_keeps_whole_records(tmp_path):
    mnt = tmp_path / "small"
    if not _tmpfs(mnt, "64k"):
        pytest.skip("needs root to mount a 64 kB tmpfs (the wrapper test below covers ENOSPC)")
    try:
        w = CaptureWriter(mnt / "full.kcap", [{"index": 0, "protocol": "xbus", "segment": "pelvis"}],
                          flush_s=0.0)
        payload = bytes(range(200))
        for i in range(1000):  # 214 kB into 64 kB: the disk fills up
            w.write(i, 0, payload)
        assert w.write_errors >= 1 and "No space left" in w.last_write_error
        assert w.records_lost > 0 and w.records + w.records_lost == 1000
        w.close()
        records = list(CaptureReader(mnt / "full.kcap"))
        assert len(records) == w.records > 0  # every record on disk is whole
        assert [r.host_ns for r in records] == list(range(len(records)))
        assert all(r.data == payload for r in records)
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


def test_recorder_keeps_running_on_a_full_disk_and_resumes_when_space_returns(tmp_path, monkeypatch):
    capture = write_capture(tmp_path / "src.kcap", 6.0)
    wrappers: list[_FullDisk] = []
    real_open = CaptureWriter._open_file

    def small_disk(self):
        f = real_open(self)
        wrappers.append(_FullDisk(f, 120_000))
        return wrappers[-1]

    monkeypatch.setattr(CaptureWriter, "_open_file", small_disk)
    with Replayer(capture, tmp_path / "pty", speed=1.0) as rp:
        out = tmp_path / "rec.kcap"
        recorder = Recorder(box_for(rp), out, flush_s=0.1)
        stop = threading.Event()
        seen = []
        thread = threading.Thread(target=lambda: seen.append(recorder.run(stop=stop)), daemon=True)
        thread.start()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (recorder.stats().write_errors and wrappers):
            time.sleep(0.05)
        full = recorder.stats()
        assert full.write_errors >= 1 and "No space left" in full.last_write_error
        time.sleep(1.0)
        wrappers[0].free(10_000_000)  # space freed: recording resumes
        while time.monotonic() < deadline and not all(s.state == "done" for s in rp.status()):
            time.sleep(0.05)
        stop.set()
        thread.join(15)
    final = seen[0]
    assert final.records_lost > 0 and final.write_errors >= 1
    samples, stats = decode(out)
    for seg in SEGMENTS:
        idx = [sample_index(s.gyr_rad_s) for s in samples[seg]]
        assert idx == sorted(set(idx)) and idx[-1] == 1199, seg  # resumed and reached the end
        assert stats[seg]["bad_checksums"] == 0 and stats[seg]["malformed"] == 0
    assert sum(len(v) for v in samples.values()) < 7 * 1200  # the full-disk span is missing


def test_angle_csv_on_a_full_disk_keeps_whole_rows_and_resumes(tmp_path):
    """The run's angle CSV on a 64 kB tmpfs that fills up, then gets space back: the listener counts
    the failed writes (the pipeline goes on), every row in the file is whole and correct."""
    from kinestream.angles_file import read_angle_csv
    from kinestream.listeners import CsvListener
    from kinestream.records import JointAngles

    mnt = tmp_path / "small"
    if not _tmpfs(mnt, "64k"):
        pytest.skip("needs root to mount a 64 kB tmpfs")
    try:
        filler = mnt / "filler"
        filler.write_bytes(b"x" * 40_000)
        lst = CsvListener(mnt / "angles.csv", flush_s=0.0)

        def row(i: int) -> JointAngles:
            return JointAngles(i * 0.005, np.full(18, float(i % 90)), std_deg=np.ones(18))

        for i in range(300):  # ~100 kB of rows into ~24 kB of space
            lst.on_angles(row(i))
        assert lst.write_errors > 0 and "No space left" in lst.last_write_error
        filler.unlink()  # space comes back
        errors = lst.write_errors
        for i in range(300, 360):
            lst.on_angles(row(i))
        lst.close()
        assert lst.write_errors == errors  # writing works again
        t, a = read_angle_csv(mnt / "angles.csv")
        idx = np.round(t / 0.005).astype(int)
        assert len(t) > 60 and np.all(np.diff(t) > 0)
        assert idx[-1] == 359 and np.all(a == (idx % 90)[:, None])  # every row whole and correct
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


def _last_row_time(path: Path) -> float | None:
    """Output time of the last whole row of an angle CSV (None while it has none)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    lines = data[: data.rfind(b"\n") + 1].splitlines()
    if len(lines) < 2:
        return None
    return float(lines[-1].split(b",", 1)[0])


@pytest.mark.slow
def test_kill_9_during_run_keeps_whole_rows_and_restart_appends(tmp_path):
    from kinestream.angles_file import read_angle_csv
    from kinestream.sim import simulate, write_recording

    rec = write_recording(simulate("treadmill", 40.0, seed=4), tmp_path / "sim") / "recording.kcap"
    csv = tmp_path / "angles.csv"
    argv = [sys.executable, "-m", "kinestream", "run", str(rec), "--no-zenoh", "-o", str(csv),
            "--selfcal-s", "5", "--state-dir", str(tmp_path / "state")]
    proc = subprocess.Popen(argv + ["--speed", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen: list[tuple[float, float]] = []  # (wall s, last row time s) each time the file grew
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            t = _last_row_time(csv)
            if t is not None and (not seen or t > seen[-1][1]):
                seen.append((time.monotonic(), t))
            if seen and seen[-1][0] - seen[0][0] > 5.0:
                break
            time.sleep(0.02)
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        killed = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert len(seen) >= 4, seen
    before = csv.read_bytes()
    assert _last_row_time(csv) >= seen[-1][1]  # nothing that had reached the file is lost
    assert killed - seen[-1][0] < 5.0
    t0, a0 = read_angle_csv(csv)
    assert len(t0) > 200 and np.all(np.diff(t0) > 0)
    # A restart appends to the same file after the last whole row; nothing before it changes.
    res = subprocess.run(argv + ["--speed", "max"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr[-2000:]
    after = csv.read_bytes()
    whole = before[: before.rfind(b"\n") + 1]
    assert after.startswith(whole) and len(after) > len(before)
    t1, _ = read_angle_csv(csv)
    assert len(t1) > len(t0) + 1000 and np.array_equal(t1[: len(t0)], t0)


def test_pipeline_health_reports_output_write_errors(tmp_path):
    """A failing angle CSV shows in the health snapshot's ``outputs`` with its error."""
    from kinestream.estimator.streaming import StreamingEstimator
    from kinestream.listeners import CsvListener
    from kinestream.pipeline import Pipeline

    lst = CsvListener(tmp_path / "a.csv")
    lst.write_errors, lst.last_write_error = 3, "No space left on device"
    doc = Pipeline([], StreamingEstimator(), [lst]).health()
    assert doc["outputs"] == {str(lst.path): {"write_errors": 3, "last_error": "No space left on device"}}
    lst.close()


def test_angle_rows_reach_the_file_within_one_second(tmp_path):
    """What a kill -9 of ``run`` can lose: rows handed to the CSV listener are in the file (the page
    cache survives the process) at most ``flush_s`` = 1 s later, checked while writing at 200 Hz."""
    from kinestream.listeners import CsvListener
    from kinestream.records import JointAngles

    lst = CsvListener(tmp_path / "angles.csv")
    written: list[tuple[float, float]] = []  # (wall s, row time s)
    start = time.monotonic()
    i = 0
    while time.monotonic() - start < 3.5:
        t = i * 0.005
        lst.on_angles(JointAngles(t, np.zeros(18)))
        now = time.monotonic()
        written.append((now, t))
        on_disk = _last_row_time(lst.path)
        # the newest row written more than 1 s ago must be on disk
        old = [rt for w, rt in written if now - w > 1.0]
        if old:
            assert on_disk is not None and on_disk >= old[-1], (now - start, on_disk, old[-1])
        i += 1
        time.sleep(0.005)
    lst.close()
    assert i > 300
