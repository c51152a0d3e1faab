"""A simulated device's end of a loopback UDP link, with the kernel's receive time of every command.

For a device whose physics is timed by the host's commands (the relay board: how far the plunger
travels is how long its relay was on), the simulator must know when each command was sent, not when
its own thread got round to reading it: on a busy 2-core VM either process can be descheduled for
tens of milliseconds, and at x20 simulated time that is a second of plunger travel. A pty cannot say
when bytes arrived, and TCP merges segments that queue up under one stamp; a datagram keeps its own
(SO_TIMESTAMPING: stamped as the kernel queues it, which on loopback is as the sender sends). Each
write of the host is one datagram, so a frame also keeps its boundaries. The driver opens
`udp://127.0.0.1:<port>` through rainbot.shared.serialport, with the serial API of a tty.
"""

from __future__ import annotations

import select
import socket
import struct
import threading
import time
from collections.abc import Callable

SO_TIMESTAMPING = getattr(socket, "SO_TIMESTAMPING", 37)
_RX_SOFTWARE, _SOFTWARE = 1 << 3, 1 << 4

OnBytes = Callable[[bytes, float], None]  # (data, time.perf_counter() when the kernel received it)


def realtime_offset(tries: int = 3) -> float:
    """time.time() - time.perf_counter(), from the closest of a few back-to-back readings: a thread
    descheduled between two readings (a busy host, or a virtual CPU the hypervisor paused) would
    otherwise shift a stamp by as long as it was away, and x40 simulated time makes 4 ms a 0.16 s press."""
    best = (float("inf"), 0.0)
    for _ in range(tries):
        a = time.perf_counter()
        r = time.time()
        b = time.perf_counter()
        best = min(best, (b - a, r - (a + b) / 2))
    return best[1]


class DatagramDevice:
    def __init__(self, on_bytes: OnBytes, port: int = 0, name: str = "udp") -> None:
        self.name = name
        self._on_bytes = on_bytes
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(("127.0.0.1", port))
        self._sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPING, _RX_SOFTWARE | _SOFTWARE)
        self.port = self._sock.getsockname()[1]
        self.endpoint = f"udp://127.0.0.1:{self.port}"
        self._peer: tuple[str, int] | None = None  # the host that wrote last: answers go there
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._read, name=f"udp-{name}", daemon=True)
        self._thread.start()

    def write(self, data: bytes) -> None:
        if self._peer is not None and not self._closed.is_set():
            try:
                self._sock.sendto(data, self._peer)
            except OSError:
                pass

    def _read(self) -> None:
        while not self._closed.is_set():
            try:
                r, _, _ = select.select([self._sock], [], [], 0.1)
                if not r:
                    continue
                data, anc, _flags, peer = self._sock.recvmsg(4096, 1024)
            except (OSError, ValueError):
                return
            t = time.perf_counter()
            for level, kind, raw in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPING and len(raw) >= 16:
                    sec, ns = struct.unpack("qq", raw[:16])
                    # The kernel's stamp is wall-clock time: say it in perf_counter seconds.
                    t = min(t, sec + ns * 1e-9 - realtime_offset())
            self._peer = peer
            if data:
                self._on_bytes(data, t)

    def close(self) -> None:
        self._closed.set()
        self._thread.join(timeout=2)
        self._sock.close()
