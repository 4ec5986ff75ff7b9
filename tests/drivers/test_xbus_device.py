"""The Xbus configuration conversation over a pty: against the emulator, a silent and an erroring device."""

from __future__ import annotations

import os
import select
import threading
import time

import pytest
import serial

from kinestream.drivers.xbus import (
    DID_ACCELERATION,
    DID_PACKET_COUNTER,
    DID_RATE_OF_TURN,
    DID_SAMPLE_TIME_FINE,
    DID_STATUS_WORD,
    MID_DEVICE_ID,
    MID_ERROR,
    MID_GOTO_CONFIG,
    MID_GOTO_CONFIG_ACK,
    MID_GOTO_MEASUREMENT,
    MID_GOTO_MEASUREMENT_ACK,
    MID_REQ_DID,
    MID_SET_OUTPUT_CONFIGURATION,
    MID_WAKEUP,
    MID_WAKEUP_ACK,
    XbusParser,
    encode_message,
    encode_mtdata2,
)
from kinestream.drivers.xbus_device import (
    XbusDeviceEmulator,
    configure_device,
    configure_hook,
    describe_error,
    output_configuration_payload,
    parse_output_configuration,
)
from kinestream.errors import DeviceError


class FakeDevice:
    """Drives an XbusDeviceEmulator on the master side of a pty (or stays silent)."""

    def __init__(self, emulator: XbusDeviceEmulator | None, wakeup: bool = True,
                 stream_before_config: int = 0, data_after_ack: int = 3) -> None:
        self.master, slave = os.openpty()
        self.path = os.ttyname(slave)
        os.close(slave)
        self.emulator = emulator
        self.wakeup = wakeup
        self.stream_before_config = stream_before_config
        self.data_after_ack = data_after_ack
        self.host_bytes = bytearray()
        self.sent_data = bytearray()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        p = select.poll()
        p.register(self.master, select.POLLIN)
        while not self.stop.is_set():  # POLLHUP on the master: nobody holds the slave open yet
            ev = p.poll(0)
            if not ev or not ev[0][1] & select.POLLHUP:
                break
            time.sleep(0.002)
        time.sleep(0.05)  # the host's open has flushed its input by now
        emu = self.emulator
        if emu is not None and self.wakeup:
            os.write(self.master, emu.power_on(time.monotonic()))
        counter = 0
        for _ in range(self.stream_before_config):  # a device that was already measuring
            os.write(self.master, encode_mtdata2(counter, counter, (0, 0, 9.81), (0, 0, 0)))
            counter += 1
        if emu is not None and not self.wakeup:
            emu.state = emu.MEASUREMENT
        streamed = 0
        while not self.stop.is_set():
            ev = p.poll(5)
            if ev and ev[0][1] & select.POLLIN:
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    return
                self.host_bytes += data
                if emu is not None:
                    reply = emu.receive(data, time.monotonic())
                    if emu.measuring and streamed < self.data_after_ack:
                        # The ack and the first samples in one write: the host must split them.
                        for _ in range(self.data_after_ack):
                            msg = encode_mtdata2(counter, counter, (0, 0, 9.81), (0, 0, 0))
                            reply += msg
                            self.sent_data += msg
                            counter += 1
                            streamed += 1
                    if reply:
                        os.write(self.master, reply)
            if emu is not None:
                emu.poll(time.monotonic())

    def close(self) -> None:
        if self.stop.is_set():
            return
        self.stop.set()
        self.thread.join(2)
        os.close(self.master)


@pytest.fixture
def opened():
    made = []

    def _open(device: FakeDevice) -> serial.Serial:
        ser = serial.Serial(device.path, 921600, timeout=0.05, exclusive=True)
        made.append((device, ser))
        return ser

    yield _open
    for device, ser in made:
        ser.close()
        device.close()


def _host_mids(data: bytes) -> list[int]:
    return [m.mid for m in XbusParser().feed(bytes(data))]


def test_conversation_against_the_emulator(opened):
    emu = XbusDeviceEmulator(0x0380ABCD)
    dev = FakeDevice(emu)
    ser = opened(dev)
    session = configure_device(ser, "pelvis", 100)
    assert session.device_id == 0x0380ABCD
    assert session.woke_up
    assert emu.measuring
    want = [(i, 100) for i in (DID_PACKET_COUNTER, DID_SAMPLE_TIME_FINE, DID_ACCELERATION,
                               DID_RATE_OF_TURN, DID_STATUS_WORD)]
    assert session.output_configuration == want
    assert emu.output_configuration == want
    assert _host_mids(dev.host_bytes) == [MID_WAKEUP_ACK, MID_GOTO_CONFIG, MID_REQ_DID,
                                          MID_SET_OUTPUT_CONFIGURATION, MID_GOTO_MEASUREMENT]
    # Everything after GoToMeasurementAck is the data stream, byte-exact, none of it lost.
    time.sleep(0.05)
    rest = ser.read(ser.in_waiting or 1)
    assert session.leftover[1] + rest == bytes(dev.sent_data)
    assert session.leftover[1].startswith(encode_mtdata2(0, 0, (0, 0, 9.81), (0, 0, 0)))
    assert session.duration_s < 1.0


def test_device_already_measuring_is_stopped_and_reconfigured(opened):
    emu = XbusDeviceEmulator(7)
    dev = FakeDevice(emu, wakeup=False, stream_before_config=20)
    ser = opened(dev)
    session = configure_device(ser, "thigh_r", 200, wakeup_wait_s=0.05)
    assert not session.woke_up
    assert session.device_id == 7
    assert MID_WAKEUP_ACK not in _host_mids(dev.host_bytes)
    assert session.leftover[1] == bytes(dev.sent_data)[: len(session.leftover[1])]


def test_silent_device_times_out_naming_port_and_step(opened):
    dev = FakeDevice(None)
    ser = opened(dev)
    t0 = time.monotonic()
    with pytest.raises(DeviceError) as info:
        configure_device(ser, "foot_l", 200, timeout_s=0.1, retries=3, wakeup_wait_s=0.05)
    elapsed = time.monotonic() - t0
    msg = str(info.value)
    assert msg.startswith("foot_l: no answer to GoToConfig after 3 tries of 0.1 s")
    assert "\n" not in msg
    assert 0.3 <= elapsed < 1.5
    time.sleep(0.05)
    assert _host_mids(dev.host_bytes) == [MID_GOTO_CONFIG] * 3


@pytest.mark.parametrize(
    "mid, step, code_text",
    [
        (MID_SET_OUTPUT_CONFIGURATION, "SetOutputConfiguration", "0x21 (invalid parameter)"),
        (MID_REQ_DID, "ReqDID", "0x04 (invalid message)"),
        (MID_GOTO_MEASUREMENT, "GoToMeasurement", "0x28 (device error)"),
    ],
)
def test_error_answer_names_port_step_and_code(opened, mid, step, code_text):
    code = int(code_text[2:4], 16)
    emu = XbusDeviceEmulator(1, errors={mid: code})
    ser = opened(FakeDevice(emu))
    with pytest.raises(DeviceError) as info:
        configure_device(ser, "shank_r", 200, timeout_s=0.2)
    assert str(info.value).startswith(f"shank_r: device answered {step} with Error {code_text}")


def test_closed_port_is_a_device_error(opened):
    dev = FakeDevice(None)
    ser = opened(dev)
    dev.close()
    with pytest.raises(DeviceError, match="hub0: port failed during configuration"):
        configure_device(ser, "hub0", 200, timeout_s=0.1, wakeup_wait_s=0.05)


def test_emulator_state_machine():
    emu = XbusDeviceEmulator(0x11223344, wakeup_timeout_s=0.5)
    assert emu.power_on(10.0) == encode_message(MID_WAKEUP)
    emu.poll(10.4)
    assert not emu.measuring
    emu.poll(10.5)  # nobody acknowledged the WakeUp: measure with the stored configuration
    assert emu.measuring
    # While measuring only GoToConfig and ReqDID are obeyed.
    assert emu.receive(encode_message(MID_SET_OUTPUT_CONFIGURATION, output_configuration_payload(50)),
                       11.0) == b""
    assert emu.receive(encode_message(MID_REQ_DID), 11.0) == encode_message(MID_DEVICE_ID,
                                                                              bytes.fromhex("11223344"))
    # Split across calls, the parser still finds the message.
    msg = encode_message(MID_GOTO_CONFIG)
    assert emu.receive(msg[:2], 11.1) == b""
    assert emu.receive(msg[2:], 11.1) == encode_message(MID_GOTO_CONFIG_ACK)
    assert emu.state == emu.CONFIG
    assert emu.receive(encode_message(MID_SET_OUTPUT_CONFIGURATION, b"\x10\x20\x00"), 11.2) == \
        encode_message(MID_ERROR, b"\x04")
    assert emu.receive(encode_message(MID_SET_OUTPUT_CONFIGURATION, b"\x10\x20\x00\x00"), 11.2) == \
        encode_message(MID_ERROR, b"\x03")
    assert emu.receive(encode_message(0x77), 11.3) == encode_message(MID_ERROR, b"\x04")
    assert emu.receive(encode_message(MID_GOTO_MEASUREMENT), 11.4) == encode_message(MID_GOTO_MEASUREMENT_ACK)
    assert emu.measuring
    # A WakeUpAck keeps a freshly powered device in configuration mode past the timeout.
    emu.power_on(20.0)
    emu.receive(encode_message(MID_WAKEUP_ACK), 20.1)
    emu.poll(30.0)
    assert emu.state == emu.CONFIG
    # wakeup_timeout_s=None waits for the host forever.
    lazy = XbusDeviceEmulator(1, wakeup_timeout_s=None)
    lazy.power_on(0.0)
    lazy.poll(1e6)
    assert lazy.state == lazy.WAKEUP


def test_output_configuration_payload_round_trip():
    payload = output_configuration_payload(400)
    assert payload == bytes.fromhex("1020019010600190402001908020019" "0e0200190")
    assert parse_output_configuration(payload)[2] == (DID_ACCELERATION, 400)
    assert parse_output_configuration(payload[:-1]) is None
    with pytest.raises(ValueError):
        output_configuration_payload(70000)
    assert describe_error(b"\x21") == "0x21 (invalid parameter)"
    assert describe_error(b"\x99") == "0x99"
    assert describe_error(b"") == "without an error code"


def test_configure_hook_configures_xbus_ports_only(opened):
    from kinestream.config import PortConfig

    ports = [PortConfig("hub0", "/dev/null", "khub", sensors={0: "pelvis"}),
             PortConfig("pelvis", "/dev/x", "xbus", segment="pelvis", output_rate_hz=None)]
    sessions = []
    hook = configure_hook(ports, timeout_s=0.3, default_rate_hz=400,
                          on_session=lambda i, s: sessions.append((i, s)))
    assert hook(0, None) is None  # hub ports have no conversation (the port is not touched)
    emu = XbusDeviceEmulator(0xABCD)
    dev = FakeDevice(emu)
    leftover = hook(1, opened(dev))
    assert [i for i, _ in sessions] == [1] and sessions[0][1].device_id == 0xABCD
    assert emu.output_configuration[0] == (DID_PACKET_COUNTER, 400)
    assert leftover == sessions[0][1].leftover and leftover[1].startswith(b"\xfa\xff\x36")
