"""systemd's readiness and watchdog protocol (sd_notify): datagrams to $NOTIFY_SOCKET, nothing without it.

A unit with Type=notify waits for READY=1; with WatchdogSec= it restarts a service whose WATCHDOG=1
pings stop (a hung process), and ExecStopPost's halt makes its hardware safe first. Outside systemd
every call is a no-op.
"""

from __future__ import annotations

import os
import socket
import time


def notify(message: str) -> bool:
    """Send one sd_notify message; False when not under systemd (or the socket is gone)."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr.startswith("@"):  # an abstract socket
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.connect(addr)
            s.sendall(message.encode())
        return True
    except OSError:
        return False


class Watchdog:
    """Pings at half the interval systemd asked for (WATCHDOG_USEC, for this process)."""

    def __init__(self) -> None:
        usec = os.environ.get("WATCHDOG_USEC")
        pid = os.environ.get("WATCHDOG_PID")
        mine = pid is None or pid == str(os.getpid())
        self.period = int(usec) / 2e6 if usec and usec.isdigit() and mine else None
        self._last = 0.0

    def ping(self) -> None:
        """From the loop whose progress proves the service works; at most one datagram per half-interval."""
        if self.period is not None and time.monotonic() - self._last >= self.period:
            self._last = time.monotonic()
            notify("WATCHDOG=1")
