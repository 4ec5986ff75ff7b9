"""systemd service notifications (``Type=notify``) without extra packages.

``sd_notify("READY=1")`` once the IMUs stream and the Zenoh session is open; ``WATCHDOG=1`` from
the main pipeline loop while fresh samples flow (never from a timer thread, which would hide a
stuck pipeline); ``STATUS=...`` free text shown by ``systemctl status``; ``STOPPING=1`` on shutdown.
Everything is a no-op when ``NOTIFY_SOCKET`` is unset (not started by systemd).
"""

from __future__ import annotations

import logging
import os
import socket
import time

log = logging.getLogger(__name__)


def sd_notify(msg: str) -> bool:
    """Send one notification datagram to systemd.

    Args:
        msg: newline-separated ``KEY=VALUE`` assignments, e.g. ``"READY=1\\nSTATUS=streaming"``.

    Returns:
        True if sent; False when not under systemd or when the socket is unreachable (logged).
    """
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr[0] == "@":
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.connect(addr)
            s.sendall(msg.encode())
    except OSError as exc:
        log.warning("sd_notify to %s failed: %s", os.environ.get("NOTIFY_SOCKET"), exc)
        return False
    return True


def watchdog_interval_s() -> float | None:
    """``WatchdogSec`` of this service in seconds, or None when the watchdog is off or not ours."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and pid.strip() != str(os.getpid())):
        return None
    try:
        value = int(usec)
    except ValueError:
        log.warning("ignoring WATCHDOG_USEC=%r (not an integer)", usec)
        return None
    return value / 1e6 if value > 0 else None


class Watchdog:
    """Rate-limited ``WATCHDOG=1`` for the main loop: call :meth:`kick` on every fresh sample batch.

    Sends at most once per half watchdog interval (systemd's recommendation); does nothing when
    the service has no watchdog.
    """

    def __init__(self, interval_s: float | None = None):
        self.interval_s = watchdog_interval_s() if interval_s is None else interval_s
        self._last = -float("inf")

    def kick(self, now: float | None = None) -> bool:
        """Send ``WATCHDOG=1`` if half the interval has passed since the last one; True if sent."""
        if not self.interval_s:
            return False
        now = time.monotonic() if now is None else now
        if now - self._last < self.interval_s / 2:
            return False
        self._last = now
        return sd_notify("WATCHDOG=1")
