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
