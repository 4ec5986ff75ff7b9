"""Driver-level faults on ptys: each is counted, flagged and logged; the rest of the data is intact.

One synthetic capture carries a different fault on each of six ports (the pelvis stays clean), is
replayed through ptys into the recorder (Xbus conversation on every open) and decoded. Every sample
carries its own sample number (see ``faultgen.signal``), so "intact" is checked value by value.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from faultgen import Fault, sample_index, signal, write_capture
from ptyrig import replay_and_record

from kinestream.conventions import SEGMENTS
from kinestream.records import SampleFlag
from kinestream.replay import Unplug
from kinestream.sim import simulate, write_recording
from kinestream.sources import CaptureSource

RATE = 200
SECONDS = 7.0
N = int(SECONDS * RATE)
FAULTS = [
    Fault("thigh_r", "truncate", at=200, count=5),
    Fault("thigh_l", "garbage", at=300, count=40),
    Fault("shank_r", "nan", at=400, count=3),
    Fault("shank_r", "inf", at=500, count=2),
    Fault("shank_l", "saturate", at=600, count=4),
    Fault("foot_r", "clockjump", at=700, count=30),
    Fault("foot_l", "reboot", at=800),
]


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    capture = write_capture(tmp / "faulty.kcap", SECONDS, FAULTS)
    return replay_and_record(capture, tmp, speed=1.0)  # real time: the device clocks match the host


def _indices(samples) -> list[int]:
    return [sample_index(s.gyr_rad_s) for s in samples]


def _assert_intact(segment: str, samples, skip: set[int] = frozenset()) -> None:
    """Every sample holds exactly the values sent for its sample number, in order, none twice."""
    k = SEGMENTS.index(segment)
    idx = _indices(samples)
    assert idx == sorted(set(idx)), f"{segment}: samples out of order or repeated"
    for s, n in zip(samples, idx, strict=True):
        if n in skip:
            continue
        acc, gyr = signal(k, n)
        assert tuple(s.acc_m_s2) == acc and tuple(s.gyr_rad_s) == gyr, (segment, n)


def test_clean_port_is_complete_and_ports_were_configured(rig):
    assert _indices(rig.samples["pelvis"]) == list(range(N))
    _assert_intact("pelvis", rig.samples["pelvis"])
    assert all(p.port.connects == 1 and p.port.disconnects == 0 for p in rig.record.ports
               if p.name != "foot_l")  # foot_l restarts (see the reboot test)
    assert len(rig.record.device_ids) == 7  # every device answered the conversation
    assert rig.stats["pelvis"]["dropped_bytes"] == 0 and rig.stats["pelvis"]["bad_checksums"] == 0


def test_truncated_messages_are_counted_and_only_they_are_lost(rig):
    got = _indices(rig.samples["thigh_r"])
    assert got == [n for n in range(N) if not 200 <= n < 205]
    _assert_intact("thigh_r", rig.samples["thigh_r"])
    st = rig.stats["thigh_r"]
    assert st["dropped_bytes"] > 0 and st["counter_gaps"] == 5 and st["gap_events"] == 1
    after = rig.samples["thigh_r"][got.index(205)]
    assert after.flags & SampleFlag.GAP_BEFORE


def test_garbage_bytes_are_dropped_and_counted(rig):
    assert _indices(rig.samples["thigh_l"]) == list(range(N))
    _assert_intact("thigh_l", rig.samples["thigh_l"])
    st = rig.stats["thigh_l"]
    assert 1 <= st["dropped_bytes"] <= 40 and st["counter_gaps"] == 0
    assert rig.record.ports[SEGMENTS.index("thigh_l")].dropped_bytes == st["dropped_bytes"]


def test_nan_and_inf_samples_are_flagged_invalid(rig):
    samples = rig.samples["shank_r"]
    bad = {400, 401, 402, 500, 501}
    assert _indices(samples) == list(range(N))
    _assert_intact("shank_r", samples, skip=bad)
    invalid = {sample_index(s.gyr_rad_s) for s in samples if s.flags & SampleFlag.INVALID}
    assert invalid == bad and rig.stats["shank_r"]["invalid"] == 5
    assert all(not s.valid for s in samples if sample_index(s.gyr_rad_s) in bad)
    assert math.isnan(samples[400].acc_m_s2[0]) and math.isinf(samples[500].acc_m_s2[0])


def test_saturated_samples_are_flagged(rig):
    samples = rig.samples["shank_l"]
    _assert_intact("shank_l", samples)
    sat = {sample_index(s.gyr_rad_s) for s in samples if s.flags & SampleFlag.SATURATED}
    assert sat == {600, 601, 602, 603} and rig.stats["shank_l"]["saturated"] == 4
    assert all(s.valid for s in samples)  # saturated is a warning, the sample still counts


#: Bound on a re-established time mapping's offset, s: host-arrival jitter, far below the seconds a
#: lost mapping is off.
HOST_JITTER_BOUND_S = 0.1


def _host_time_offset(rig, segment: str, at: int) -> float:
    """Median |t_s(segment) - t_s(pelvis)| for the same sample number from ``at`` on, s."""
    pel = {sample_index(s.gyr_rad_s): s.t_s for s in rig.samples["pelvis"]}
    d = [abs(s.t_s - pel[n]) for s in rig.samples[segment]
         if (n := sample_index(s.gyr_rad_s)) >= at + 200 and n in pel]
    return float(np.median(d))


def test_clock_jump_is_flagged_and_time_alignment_recovers(rig):
    samples = rig.samples["foot_r"]
    assert _indices(samples) == list(range(N))
    _assert_intact("foot_r", samples)
    jumped = [sample_index(s.gyr_rad_s) for s in samples if s.flags & SampleFlag.CLOCK_JUMP]
    assert jumped == [700] and rig.stats["foot_r"]["clock_jumps"] == 1
    # The 30 s leap of the device clock does not move the sample on the output time base (the bound
    # allows for host-arrival jitter of one second of fit on a loaded machine, up to 40 ms measured
    # on a loaded 2-core CI run; a lost mapping is ~30 s off).
    assert _host_time_offset(rig, "foot_r", 700) < HOST_JITTER_BOUND_S


def test_device_reboot_in_the_stream_is_configured_again(rig):
    """A device that restarts with the port open (counter reset, WakeUp, then measuring on its own):
    the host sees the WakeUp, closes and reopens the port and runs the whole conversation again."""
    samples = rig.samples["foot_l"]
    got = _indices(samples)
    _assert_intact("foot_l", samples)
    assert got[:800] == list(range(800)) and got[-1] == N - 1
    # Lost: what streamed while the port was closed, reopened (back-off 0.2 s) and configured.
    lost = sorted(set(range(N)) - set(got))
    assert lost and lost[0] >= 800 and len(lost) <= 1.5 * RATE
    assert lost == list(range(lost[0], lost[-1] + 1))
    port = rig.record.ports[SEGMENTS.index("foot_l")]
    assert port.port.connects == 2 and port.port.disconnects == 1 and "WakeUp" in port.port.last_error
    # The conversation ran again: GoToConfig, ReqDID, SetOutputConfiguration, GoToMeasurement
    # (40 bytes), plus WakeUpAck (5) if the device's WakeUp arrived after the reopen.
    host_bytes = {name: st.host_bytes for name, st in rig.replay.items()}
    assert host_bytes["pelvis"] == 45 and host_bytes["foot_l"] - 45 in (40, 45)
    st = rig.stats["foot_l"]
    assert st["clock_jumps"] == 1 and st["wakeups"] == 1
    seq = [s.seq for s in samples]
    assert seq == sorted(seq) and len(set(seq)) == len(seq)  # unwrapped counter stays monotonic
    # Same bound as the clock-leap test above: host-arrival jitter on a loaded machine, not a lost
    # mapping (the device clock restarted from zero, so a lost one is seconds off).
    assert _host_time_offset(rig, "foot_l", lost[-1]) < HOST_JITTER_BOUND_S


def test_imu_missing_from_the_start(tmp_path):
    capture = write_capture(tmp_path / "c.kcap", 3.0)
    res = replay_and_record(capture, tmp_path, speed=2.0, missing=("foot_l",))
    port = res.record.ports[SEGMENTS.index("foot_l")]
    assert not port.port.connected and port.port.connects == 0 and port.port.failed_opens >= 2
    assert "absent-foot_l" in port.port.last_error or "No such file" in port.port.last_error
    assert res.samples["foot_l"] == [] and port.samples == 0
    for seg in SEGMENTS[:-1]:
        assert _indices(res.samples[seg]) == list(range(600)), seg
        _assert_intact(seg, res.samples[seg])


def _unplug_case(tmp_path, outage_s: float, reboot: bool = False):
    """thigh_r unplugged at 2 s for ``outage_s``; with ``reboot`` the device comes back with its
    counter and clock restarted (a power cycle that re-enumerates the USB port)."""
    seconds = outage_s + 6.0
    # The restart happens while unplugged (its recorded WakeUp falls in the outage and is skipped;
    # the replayed device announces itself with WakeUp when it is plugged in again).
    faults = [Fault("thigh_r", "reboot", at=int((2.0 + outage_s / 2) * RATE))] if reboot else []
    capture = write_capture(tmp_path / "c.kcap", seconds, faults)
    res = replay_and_record(capture, tmp_path, speed=1.0, timeout_s=seconds + 30,
                            unplug=[Unplug("thigh_r", at_s=2.0, duration_s=outage_s)])
    port = res.record.ports[SEGMENTS.index("thigh_r")]
    assert port.port.disconnects == 1 and port.port.connects == 2 and port.errors == 1
    # The host ran the whole configuration conversation again on the new port (same bytes twice).
    host_bytes = {name: st.host_bytes for name, st in res.replay.items()}
    assert host_bytes["thigh_r"] == 2 * host_bytes["pelvis"] > 0
    assert res.replay["thigh_r"].unplugs == 1 and res.replay["thigh_r"].opens == 2
    got = _indices(res.samples["thigh_r"])
    _assert_intact("thigh_r", res.samples["thigh_r"])
    # Before the unplug everything arrived; after it the stream resumed within the back-off (0.5 s)
    # plus the conversation, and ran to the end.
    lost = [n for n in range(int(seconds * RATE)) if n not in set(got)]
    assert lost and lost[0] >= 2.0 * RATE - 2 and got[-1] == int(seconds * RATE) - 1
    assert outage_s * RATE <= len(lost) <= (outage_s + 1.5) * RATE
    assert lost == list(range(lost[0], lost[-1] + 1))  # one hole, the outage
    st = res.stats["thigh_r"]
    if reboot:
        assert st["clock_jumps"] == 1 and st["counter_gaps"] == 0
        assert _host_time_offset(res, "thigh_r", lost[-1]) < HOST_JITTER_BOUND_S
    else:
        assert st["gap_events"] == 1 and st["counter_gaps"] == len(lost) and st["clock_jumps"] == 0
    for seg in SEGMENTS:
        if seg != "thigh_r":
            assert _indices(res.samples[seg]) == list(range(int(seconds * RATE))), seg
    return res


def test_device_rebooted_with_port_reenumeration_is_configured_again(tmp_path):
    _unplug_case(tmp_path, 2.0, reboot=True)


@pytest.mark.slow
def test_port_unplugged_for_ten_seconds(tmp_path):
    _unplug_case(tmp_path, 10.0)


def test_simulator_garbage_and_bitflips_are_counted_rest_intact(tmp_path):
    """The simulator's wire faults: every sample that survives equals the clean one bit for bit."""
    result = simulate("treadmill", 4.0, seed=5)
    clean = write_recording(result, tmp_path / "clean")
    faulty = write_recording(result, tmp_path / "faulty", faults="garbage=4,bitflips=1e-4")
    res = replay_and_record(faulty / "recording.kcap", tmp_path, speed=2.0)
    ref: dict[str, dict[int, tuple]] = {}
    for s in CaptureSource(clean / "recording.kcap"):
        ref.setdefault(s.segment, {})[s.seq] = (tuple(s.acc_m_s2), tuple(s.gyr_rad_s))
    bad_checksums = sum(st["bad_checksums"] for st in res.stats.values())
    dropped = sum(st["dropped_bytes"] for st in res.stats.values())
    assert bad_checksums >= 3 and dropped > 0
    lost = 0
    for seg, samples in res.samples.items():
        assert samples, seg
        for s in samples:
            assert (tuple(s.acc_m_s2), tuple(s.gyr_rad_s)) == ref[seg][s.seq], (seg, s.seq)
        lost += len(ref[seg]) - len(samples)
        assert res.stats[seg]["counter_gaps"] == len(ref[seg]) - len(samples)
    # A flipped bit costs the message it is in (and at most the next one while resynchronising).
    assert 0 < lost <= 2 * bad_checksums + 7


def test_live_source_configures_a_restarted_device_again(tmp_path):
    """The pipeline's live source over ptys: a device restarting in the stream is reopened and
    configured again; the other ports keep flowing; samples stay on the output time base."""
    import threading
    import time

    from ptyrig import box_for

    from kinestream.live_source import LiveSource
    from kinestream.replay import Replayer

    capture = write_capture(tmp_path / "c.kcap", 5.0, [Fault("foot_l", "reboot", at=400)])
    got: dict[str, list] = {}
    with Replayer(capture, tmp_path / "pty", speed=1.0) as rp:
        stop = threading.Event()
        src = LiveSource(box_for(rp), stop=stop)

        def consume() -> None:
            for s in src:
                got.setdefault(s.segment, []).append(s)

        thread = threading.Thread(target=consume, daemon=True)
        thread.start()
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and not all(s.state == "done" for s in rp.status()):
            time.sleep(0.05)
        time.sleep(0.3)
        status = {s.name: s for s in src.reader.status()}
        stats = src.stats
        stop.set()
        thread.join(10)
        src.close()
    assert status["foot_l"].connects == 2 and "WakeUp" in status["foot_l"].last_error
    assert stats["foot_l"]["wakeups"] == 1 and stats["foot_l"]["clock_jumps"] == 1
    assert all(status[s].connects == 1 for s in SEGMENTS if s != "foot_l")
    idx = _indices(got["foot_l"])
    # (stopping the source drops what its 50 ms reorder buffer still holds)
    assert idx[:400] == list(range(400)) and idx[-1] >= 975 and len(idx) >= 1000 - 1.5 * RATE
    pel = {sample_index(s.gyr_rad_s): s.t_s for s in got["pelvis"]}
    late = [abs(s.t_s - pel[n]) for s in got["foot_l"]
            if (n := sample_index(s.gyr_rad_s)) >= 800 and n in pel]
    # one second of fit after the restart, with a loaded machine's read latency
    assert late and np.median(late) < HOST_JITTER_BOUND_S
    for seg in SEGMENTS[:-1]:
        assert len(got[seg]) >= 975, seg
