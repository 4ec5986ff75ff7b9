"""PortReader over ptys: completeness at 7 x 200 Hz, unplug/replug, back-off, queue overflow, locks."""

from __future__ import annotations

import os
import random
import threading
import time
from pathlib import Path

import pytest

from kinestream.drivers.serial_port import Chunk, PortReader, PortSpec


class Pty:
    """A pty whose slave is reached through a symlink, like /dev/serial/by-id/... ."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.master = -1
        self.plug()

    def plug(self) -> None:
        self.master, slave = os.openpty()
        target = os.ttyname(slave)
        os.close(slave)
        tmp = self.link.with_name(self.link.name + ".tmp")
        os.symlink(target, tmp)
        os.replace(tmp, self.link)

    def unplug(self) -> None:
        self.link.unlink()
        os.close(self.master)
        self.master = -1

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self.master, view)
            view = view[n:]

    def close(self) -> None:
        if self.master >= 0:
            os.close(self.master)
            self.master = -1


@pytest.fixture
def ptys(tmp_path):
    made: list[Pty] = []

    def make(n: int) -> list[Pty]:
        new = [Pty(tmp_path / f"imu{len(made) + i}") for i in range(n)]
        made.extend(new)
        return new

    yield make
    for p in made:
        p.close()


def _specs(ps: list[Pty]) -> list[PortSpec]:
    return [PortSpec(p.link.name, str(p.link)) for p in ps]


def _collect(reader: PortReader, n: int) -> list[bytearray]:
    out = [bytearray() for _ in range(n)]
    for c in reader.drain():
        out[c.port] += c.data
    return out


def test_every_byte_of_seven_ports_at_200_hz_arrives_in_order(ptys):
    ports = ptys(7)
    received = [bytearray() for _ in ports]
    stamps: list[list[int]] = [[] for _ in ports]

    def sink(c: Chunk) -> None:
        received[c.port] += c.data
        stamps[c.port].append(c.host_ns)

    sent = [bytearray() for _ in ports]
    with PortReader(_specs(ports), sink=sink) as reader:
        assert reader.wait_connected(3.0)
        time.sleep(0.05)
        rng = random.Random(1)
        t_next = time.monotonic()
        for k in range(400):  # 2 s at 200 Hz, a 54-byte message per port per sample
            for i, p in enumerate(ports):
                msg = bytes([0xFA, i, k & 0xFF]) + rng.randbytes(51)
                p.write(msg)
                sent[i] += msg
            t_next += 0.005
            time.sleep(max(0.0, t_next - time.monotonic()))
        time.sleep(0.2)
        status = reader.status()
    for i in range(len(ports)):
        assert bytes(received[i]) == bytes(sent[i]), f"port {i}: {len(received[i])} of {len(sent[i])} bytes"
        assert stamps[i] == sorted(stamps[i])
        assert status[i].bytes == len(sent[i]) and status[i].overflows == 0
        assert status[i].connected and status[i].connects == 1 and status[i].reconnects == 0


def test_unplugged_port_reconnects_while_the_others_keep_flowing(ptys):
    a, b = ptys(2)
    reader = PortReader(_specs([a, b]), backoff_min_s=0.1, backoff_max_s=0.4).start()
    try:
        assert reader.wait_connected(3.0)
        time.sleep(0.05)
        a.write(b"before")
        b.write(b"b1")
        time.sleep(0.1)
        connected_since = reader.status()[0].since_ns
        a.unplug()
        t_unplug = time.monotonic_ns()
        for k in range(10):  # port b flows during the outage
            b.write(b"b%d" % k)
            time.sleep(0.05)
        st = reader.status()
        assert not st[0].connected and st[0].disconnects == 1
        assert st[0].since_ns >= t_unplug - 50_000_000 and st[0].since_ns > connected_since
        assert st[0].since_utc.endswith("+00:00")
        assert st[0].last_error  # EIO, or end of file, then "No such file" while the link is gone
        assert st[1].connected and st[1].disconnects == 0
        a.plug()
        assert reader.wait_connected(3.0, ports=[0])
        time.sleep(0.05)
        a.write(b"after")
        time.sleep(0.15)
        st = reader.status()
        got = _collect(reader, 2)
    finally:
        reader.stop()
    assert bytes(got[0]) == b"beforeafter"
    assert bytes(got[1]) == b"b1" + b"".join(b"b%d" % k for k in range(10))
    assert st[0].connected and st[0].reconnects == 1 and st[0].connects == 2
    assert st[0].failed_opens >= 1 and "No such file" in st[0].last_error
    assert st[1].reconnects == 0


def test_missing_port_is_retried_with_exponential_back_off(tmp_path):
    spec = PortSpec("pelvis", str(tmp_path / "not-plugged"))
    reader = PortReader([spec], backoff_min_s=0.1, backoff_max_s=0.4).start()
    time.sleep(1.25)  # attempts at about 0, 0.1, 0.3, 0.7, 1.1 s
    st = reader.status()[0]
    reader.stop()
    assert not st.connected and st.connects == 0
    assert 3 <= st.failed_opens <= 6, st.failed_opens  # a fixed 0.1 s retry would give about 12
    assert "No such file" in st.last_error


def test_full_queue_drops_and_counts_without_blocking(ptys):
    (p,) = ptys(1)
    reader = PortReader(_specs([p]), queue_size=3).start()
    try:
        assert reader.wait_connected(3.0)
        time.sleep(0.05)
        for k in range(10):  # separate reads: one chunk each
            p.write(bytes([k]) * 10)
            time.sleep(0.03)
        time.sleep(0.1)
        st = reader.status()[0]
        chunks = reader.drain()
    finally:
        t0 = time.monotonic()
        reader.stop()
        assert time.monotonic() - t0 < 1.0
    # Writes 30 ms apart arrive as separate reads (a loaded machine may merge a few).
    assert len(chunks) == 3 and st.chunks == 3
    assert st.overflows >= 4 and st.bytes == sum(len(c.data) for c in chunks)
    assert chunks[0].data[0] == 0


def test_exclusive_lock_keeps_a_second_reader_out(ptys):
    (p,) = ptys(1)
    first = PortReader(_specs([p])).start()
    assert first.wait_connected(10.0)  # before the second starts: otherwise either may win the lock
    second = PortReader(_specs([p]), backoff_min_s=0.1, backoff_max_s=0.1).start()
    try:
        time.sleep(0.3)
        st = second.status()[0]
        assert not st.connected and st.failed_opens >= 1
        assert "lock" in st.last_error.lower()
    finally:
        second.stop()
        first.stop()


def test_on_open_hook_runs_on_every_open_and_its_leftover_comes_first(ptys):
    (p,) = ptys(1)
    calls = []

    def on_open(index, ser):
        calls.append(index)
        if len(calls) == 1:
            raise OSError("device did not answer")  # first attempt fails: retried
        return (time.monotonic_ns(), b"LEFT")

    reader = PortReader(_specs([p]), on_open=on_open, backoff_min_s=0.05).start()
    try:
        assert reader.wait_connected(3.0)
        time.sleep(0.05)
        p.write(b"stream")
        time.sleep(0.1)
        st = reader.status()[0]
        got = _collect(reader, 1)[0]
    finally:
        reader.stop()
    assert calls == [0, 0]
    assert bytes(got) == b"LEFTstream"
    assert st.failed_opens == 1 and "device did not answer" in st.last_error


def test_stop_reads_what_is_still_buffered(ptys):
    (p,) = ptys(1)
    got = bytearray()
    gate = threading.Event()

    def sink(c):
        gate.wait(5)  # hold the reader inside the first chunk while more bytes pile up in the kernel
        got.extend(c.data)

    reader = PortReader(_specs([p]), sink=sink).start()
    assert reader.wait_connected(3.0)
    time.sleep(0.05)
    p.write(b"a")
    time.sleep(0.1)
    p.write(b"x" * 5000)
    time.sleep(0.1)
    stopper = threading.Thread(target=reader.stop)
    stopper.start()
    time.sleep(0.05)  # stop() has been asked for; the reader is still blocked in the sink
    assert not reader.running
    gate.set()
    stopper.join(5)
    assert bytes(got) == b"a" + b"x" * 5000
    assert not reader.status()[0].connected
