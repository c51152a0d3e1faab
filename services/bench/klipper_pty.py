"""klippy's pseudo-terminal (its `-I` option): lines in, responses out, M112 acted on as it is read.

As klippy's reader does, every chunk read is scanned for M112 before any of its lines is queued, so
an emergency stop overtakes whatever waits (`M400\\nM112` in one write: the shutdown comes first, then
the M400 fails with the shutdown message). Output of commands that came in through the API (Moonraker)
is echoed here too, as klippy echoes every response to every terminal; their `ok`s are not.
"""

from __future__ import annotations

import re
import threading
from pathlib import Path

from .klipper_sim import KlipperSim
from .pty import PtyDevice

_M112 = re.compile(r"^(?:[nN][0-9]+)?\s*[mM]112(?:\s|$)")


class KlipperPty:
    def __init__(self, sim: KlipperSim, path: str | Path) -> None:
        self.sim = sim
        self.path = Path(path)
        self._buf = b""
        self._lock = threading.Lock()
        self.received: list[str] = []  # every line received, for tests
        self.pty = PtyDevice(self.path, self._on_bytes, name="klipper")
        sim.on_state = lambda st: self._write([f"// Klipper state: {st}"])
        sim.on_broadcast = self._write

    def announce(self) -> None:
        """klippy coming up: its state on the terminal (a client that opened it earlier reads it)."""
        self._write([f"// Klipper state: {self.sim.state.capitalize()}"])

    def _write(self, lines: list[str]) -> None:
        if lines:
            self.pty.write(("\n".join(lines) + "\n").encode())

    def _on_bytes(self, data: bytes) -> None:
        with self._lock:
            self._buf += data
            *lines, self._buf = self._buf.split(b"\n")
        texts = [ln.decode("ascii", "replace").strip() for ln in lines]
        if any(_M112.match(t) for t in texts):
            self.sim.emergency_stop()  # out of order, ahead of everything queued
        for t in texts:
            self.received.append(t)
            self.sim.submit(t).add_done_callback(lambda fut: self._write(fut.result().lines))

    def unplug(self, seconds: float) -> None:
        """A test fault: the terminal disappears for `seconds` (wall), then returns at the same path."""
        self.pty.close()

        def back() -> None:
            self.pty = PtyDevice(self.path, self._on_bytes, name="klipper")

        threading.Timer(seconds, back).start()

    def close(self) -> None:
        self.pty.close()
