"""The Xbus configuration conversation: host side on a live port, device side for the replayer.

Host side (:func:`configure_device`), run right after a port is opened (protocols.md §1 and the
Xsens MT Low-Level Communication Protocol):

1. listen briefly for **WakeUp** (a device sends it after power-up) and answer **WakeUpAck**, which
   keeps it in configuration mode; a device that is already running sends no WakeUp, so this
   step is optional;
2. **GoToConfig** -> GoToConfigAck (a measuring device keeps streaming MTData2 until it obeys;
   those messages are skipped);
3. **ReqDID** -> DeviceID (u32, big-endian);
4. **SetOutputConfiguration** with PacketCounter, SampleTimeFine, Acceleration, RateOfTurn and
   StatusWord, each at the configured rate (u16 data id, u16 rate Hz), -> its Ack;
5. **GoToMeasurement** -> GoToMeasurementAck; the device then streams MTData2.

Each step is sent up to ``retries`` times and waits ``timeout_s`` for its answer. No answer, or an
**Error** (0x42) message, raises :class:`~kinestream.errors.DeviceError` naming the port and the
step. The bytes that follow GoToMeasurementAck in the same read are the start of the data stream
and are returned (so a recorder loses nothing); everything before them is conversation.

Device side (:class:`XbusDeviceEmulator`): a pure state machine (no I/O) the replayer drives. It
announces WakeUp when "powered on", answers the host's configuration messages (acks, device id),
and reports through :attr:`XbusDeviceEmulator.measuring` when the recorded MTData2 may flow:
after GoToMeasurement, or, like a real MTi whose WakeUp is not acknowledged, once
``wakeup_timeout_s`` has passed without a WakeUpAck / GoToConfig.
"""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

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
    MID_MTDATA2,
    MID_REQ_DID,
    MID_SET_OUTPUT_CONFIGURATION,
    MID_SET_OUTPUT_CONFIGURATION_ACK,
    MID_WAKEUP,
    MID_WAKEUP_ACK,
    XbusMessage,
    XbusParser,
    encode_message,
)
from kinestream.errors import DeviceError

log = logging.getLogger(__name__)

#: Error codes of the Xbus Error message (0x42) that the host explains by name.
ERROR_CODES: dict[int, str] = {
    0x03: "invalid period",
    0x04: "invalid message",
    0x1E: "timer overflow",
    0x20: "invalid baud rate",
    0x21: "invalid parameter",
    0x28: "device error",
}

#: Data ids requested by :func:`configure_device` (float32 acc/gyr), in this order.
OUTPUT_IDS: tuple[int, ...] = (
    DID_PACKET_COUNTER,
    DID_SAMPLE_TIME_FINE,
    DID_ACCELERATION,
    DID_RATE_OF_TURN,
    DID_STATUS_WORD,
)

_GOTO_MEASUREMENT_ACK_BYTES = encode_message(MID_GOTO_MEASUREMENT_ACK)


def output_configuration_payload(rate_hz: int, ids: tuple[int, ...] = OUTPUT_IDS) -> bytes:
    """SetOutputConfiguration payload: ``(u16 data id, u16 rate Hz)`` per id, big-endian."""
    if not 0 < int(rate_hz) <= 0xFFFF:
        raise ValueError(f"output rate {rate_hz} Hz does not fit the u16 rate field")
    return b"".join(struct.pack(">HH", i, int(rate_hz)) for i in ids)


def parse_output_configuration(payload: bytes) -> list[tuple[int, int]] | None:
    """``[(data id, rate Hz), ...]`` from a SetOutputConfiguration payload, ``None`` if malformed."""
    if not payload or len(payload) % 4:
        return None
    return [struct.unpack_from(">HH", payload, k) for k in range(0, len(payload), 4)]


def describe_error(payload: bytes) -> str:
    """Readable text of an Error (0x42) payload, e.g. ``"0x04 (invalid message)"``."""
    if not payload:
        return "without an error code"
    code = payload[0]
    name = ERROR_CODES.get(code)
    return f"0x{code:02X} ({name})" if name else f"0x{code:02X}"


@dataclass(frozen=True)
class XbusSession:
    """Result of :func:`configure_device`.

    Attributes:
        device_id: the DeviceID the device reported.
        woke_up: a WakeUp was seen (the device had just powered up).
        output_configuration: ``[(data id, rate Hz)]`` as acknowledged by the device.
        leftover: the data-stream bytes read after GoToMeasurementAck, with the host monotonic time
            of that read in ns: ``(host_ns, bytes)``.
        duration_s: time the conversation took, s.
    """

    device_id: int
    woke_up: bool
    output_configuration: list[tuple[int, int]]
    leftover: tuple[int, bytes]
    duration_s: float


class _Link:
    """Message-level I/O on an open serial port for the conversation."""

    def __init__(self, ser: serial.Serial, port: str) -> None:
        self.ser = ser
        self.port = port
        self.parser = XbusParser()
        self.pending: list[XbusMessage] = []
        self.raw = bytearray()  # bytes read since the last mark()
        self.last_read_ns = time.monotonic_ns()
        self.skipped_data = 0
        if ser.timeout is None or ser.timeout > 0.02:
            try:
                ser.timeout = 0.02  # short reads so step timeouts are kept
            except (serial.SerialException, OSError) as exc:
                raise DeviceError(f"{port}: port failed during configuration ({exc})") from None

    def mark(self) -> None:
        self.raw.clear()

    def send(self, mid: int, payload: bytes = b"") -> None:
        try:
            self.ser.write(encode_message(mid, payload))
            self.ser.flush()
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(f"{self.port}: cannot write to the port ({exc}); check the cable") from None

    def _read_some(self) -> None:
        try:
            data = self.ser.read(self.ser.in_waiting or 1)
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(f"{self.port}: port failed during configuration ({exc})") from None
        if data:
            self.last_read_ns = time.monotonic_ns()
            self.raw += data
            self.pending.extend(self.parser.feed(data))

    def wait_for(self, mids: tuple[int, ...], timeout_s: float) -> XbusMessage | None:
        """The first message with one of ``mids`` or Error, within ``timeout_s``; ``None`` if none."""
        until = time.monotonic() + timeout_s
        while True:
            while self.pending:
                msg = self.pending.pop(0)
                if msg.mid in mids or msg.mid == MID_ERROR:
                    return msg
                if msg.mid == MID_MTDATA2:
                    self.skipped_data += 1
                else:
                    log.debug("%s: ignoring message 0x%02X during configuration", self.port, msg.mid)
            if time.monotonic() >= until:
                return None
            self._read_some()


def _step(link: _Link, step: str, mid: int, payload: bytes, answer: int, timeout_s: float,
          retries: int) -> XbusMessage:
    for attempt in range(1, retries + 1):
        link.mark()
        link.send(mid, payload)
        msg = link.wait_for((answer,), timeout_s)
        if msg is None:
            log.debug("%s: no answer to %s (try %d of %d)", link.port, step, attempt, retries)
            continue
        if msg.mid == MID_ERROR:
            raise DeviceError(
                f"{link.port}: device answered {step} with Error {describe_error(msg.payload)}; "
                "check the configured output rate and the device model"
            )
        return msg
    raise DeviceError(
        f"{link.port}: no answer to {step} after {retries} tries of {timeout_s:g} s; "
        "check that the device is powered, the cable, and the baud rate"
    )


def configure_device(
    ser: serial.Serial,
    port: str,
    output_rate_hz: int,
    timeout_s: float = 0.5,
    retries: int = 3,
    wakeup_wait_s: float = 0.2,
) -> XbusSession:
    """Run the host side of the configuration conversation on an open port.

    Args:
        ser: the open port (any pyserial ``Serial``; its ``timeout`` is changed).
        port: name used in messages (segment or path).
        output_rate_hz: rate requested for every output, Hz.
        timeout_s: how long each step waits for its answer, s.
        retries: sends per step before giving up.
        wakeup_wait_s: how long to listen for a WakeUp first, s (0 to skip).

    Returns:
        :class:`XbusSession`; its ``leftover`` holds the first data-stream bytes.

    Raises:
        DeviceError: a step got no answer, an Error message, or the port failed.
    """
    t0 = time.monotonic()
    link = _Link(ser, port)
    woke_up = False
    if wakeup_wait_s > 0:
        msg = link.wait_for((MID_WAKEUP,), wakeup_wait_s)
        if msg is not None and msg.mid == MID_WAKEUP:
            link.send(MID_WAKEUP_ACK)
            woke_up = True
            log.debug("%s: WakeUp acknowledged", port)
    _step(link, "GoToConfig", MID_GOTO_CONFIG, b"", MID_GOTO_CONFIG_ACK, timeout_s, retries)
    did = _step(link, "ReqDID", MID_REQ_DID, b"", MID_DEVICE_ID, timeout_s, retries)
    if len(did.payload) not in (4, 8):
        raise DeviceError(f"{port}: DeviceID answer has {len(did.payload)} bytes (expected 4); "
                          "is this an Xsens MTi?")
    device_id = int.from_bytes(did.payload[:4], "big")
    request = output_configuration_payload(output_rate_hz)
    ack = _step(link, "SetOutputConfiguration", MID_SET_OUTPUT_CONFIGURATION, request,
                MID_SET_OUTPUT_CONFIGURATION_ACK, timeout_s, retries)
    acked = parse_output_configuration(ack.payload) or parse_output_configuration(request)
    if ack.payload and ack.payload != request:
        log.warning("%s: device adjusted the output configuration to %s", port,
                    ", ".join(f"0x{i:04X}@{r}Hz" for i, r in acked))
    _step(link, "GoToMeasurement", MID_GOTO_MEASUREMENT, b"", MID_GOTO_MEASUREMENT_ACK, timeout_s, retries)
    # The data stream starts right after the first GoToMeasurementAck read since the request.
    cut = link.raw.find(_GOTO_MEASUREMENT_ACK_BYTES)
    tail = bytes(link.raw[cut + len(_GOTO_MEASUREMENT_ACK_BYTES):]) if cut >= 0 else b""
    duration = time.monotonic() - t0
    log.info("%s: device 0x%08X configured at %d Hz in %.2f s%s", port, device_id, output_rate_hz,
             duration, " (after WakeUp)" if woke_up else "")
    return XbusSession(device_id, woke_up, acked, (link.last_read_ns, tail), duration)


def configure_hook(
    ports: Sequence,
    timeout_s: float = 0.5,
    retries: int = 3,
    default_rate_hz: int = 200,
    on_session: Callable[[int, XbusSession], None] | None = None,
) -> Callable[[int, serial.Serial], tuple[int, bytes] | None]:
    """An ``on_open`` hook for :class:`~kinestream.drivers.serial_port.PortReader`.

    Args:
        ports: per port index, an object with ``protocol``, ``name`` and ``output_rate_hz``
            (e.g. :class:`kinestream.config.PortConfig`); only ``"xbus"`` ports are configured.
        timeout_s, retries: per-step answer timeout (s) and tries, see :func:`configure_device`.
        default_rate_hz: rate used where ``output_rate_hz`` is ``None``, Hz.
        on_session: called with ``(port index, XbusSession)`` after each successful configuration.

    The hook runs :func:`configure_device` on every (re)open of an Xbus port and returns the
    first data-stream bytes, so the reader delivers exactly the measurement stream. A
    :class:`DeviceError` makes the reader close the port and retry with back-off.
    """

    def hook(index: int, ser: serial.Serial) -> tuple[int, bytes] | None:
        port = ports[index]
        if port.protocol != "xbus":
            return None
        session = configure_device(ser, port.name, port.output_rate_hz or default_rate_hz, timeout_s, retries)
        if on_session is not None:
            on_session(index, session)
        return session.leftover

    return hook


class XbusDeviceEmulator:
    """Device side of the conversation, for the replayer (pure: no I/O, no threads).

    Feed the host's bytes with :meth:`receive` (it returns the device's answers), call
    :meth:`poll` now and then (the WakeUp timeout), and stream recorded MTData2 only while
    :attr:`measuring` is true.

    Args:
        device_id: the DeviceID to report.
        wakeup_timeout_s: after WakeUp, go to measurement on our own if the host neither acks
            nor sends GoToConfig within this time, s (``None``: wait forever).
        errors: ``{mid: error code}``: answer these host messages with Error (0x42) instead (tests).
        name: label used in logs.
    """

    BOOTING = "booting"
    WAKEUP = "wakeup"
    CONFIG = "config"
    MEASUREMENT = "measurement"

    def __init__(self, device_id: int, wakeup_timeout_s: float | None = 0.5,
                 errors: dict[int, int] | None = None, name: str = "xbus") -> None:
        self.device_id = int(device_id) & 0xFFFFFFFF
        self.wakeup_timeout_s = wakeup_timeout_s
        self.errors = dict(errors or {})
        self.name = name
        self.state = self.BOOTING
        self.output_configuration: list[tuple[int, int]] = []
        self.host_messages = 0
        self._parser = XbusParser()
        self._wakeup_at: float | None = None

    @property
    def measuring(self) -> bool:
        """Recorded MTData2 may be streamed now."""
        return self.state == self.MEASUREMENT

    def power_on(self, now_s: float) -> bytes:
        """(Re)start the device: forget the host's pending bytes, return the WakeUp message."""
        self._parser = XbusParser()
        self.state = self.WAKEUP
        self._wakeup_at = now_s
        return encode_message(MID_WAKEUP)

    def poll(self, now_s: float) -> None:
        """Advance timers: an unanswered WakeUp leads to measurement after ``wakeup_timeout_s``."""
        if (self.state == self.WAKEUP and self.wakeup_timeout_s is not None
                and self._wakeup_at is not None and now_s - self._wakeup_at >= self.wakeup_timeout_s):
            log.info("%s: WakeUp not acknowledged; measuring with the stored configuration", self.name)
            self.state = self.MEASUREMENT

    def receive(self, data: bytes, now_s: float) -> bytes:
        """Bytes from the host; returns the device's answer bytes (possibly empty)."""
        out = bytearray()
        for msg in self._parser.feed(data):
            self.host_messages += 1
            out += self._answer(msg)
        return bytes(out)

    def _answer(self, msg: XbusMessage) -> bytes:
        mid = msg.mid
        if mid in self.errors:
            return encode_message(MID_ERROR, bytes((self.errors[mid] & 0xFF,)))
        if mid == MID_WAKEUP_ACK:
            if self.state == self.WAKEUP:
                self.state = self.CONFIG
            return b""
        if mid == MID_GOTO_CONFIG:
            self.state = self.CONFIG
            return encode_message(MID_GOTO_CONFIG_ACK)
        if mid == MID_REQ_DID:
            return encode_message(MID_DEVICE_ID, self.device_id.to_bytes(4, "big"))
        if self.state == self.MEASUREMENT:
            # A measuring MTi obeys only GoToConfig (and ReqDID) on this link.
            return b""
        if mid == MID_SET_OUTPUT_CONFIGURATION:
            parsed = parse_output_configuration(msg.payload)
            if parsed is None:
                return encode_message(MID_ERROR, b"\x04")
            if any(rate == 0 for _, rate in parsed):
                return encode_message(MID_ERROR, b"\x03")
            self.output_configuration = parsed
            return encode_message(MID_SET_OUTPUT_CONFIGURATION_ACK, msg.payload)
        if mid == MID_GOTO_MEASUREMENT:
            self.state = self.MEASUREMENT
            return encode_message(MID_GOTO_MEASUREMENT_ACK)
        return encode_message(MID_ERROR, b"\x04")
