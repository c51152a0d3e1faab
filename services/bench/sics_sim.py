"""A simulated MT-SICS analytical balance on a pseudo-terminal: what a real one answers (docs/devices.md,
"Analytical balance") for the mass of the liquid in one vessel of the simulated world.

It takes level-0 commands (S, SI, Z, I4, @) and answers anything else with ES; a line it cannot read as
ASCII with ET. The pan weighs the vessel's liquid at 0.01 mg readability, less what it was zeroed at;
beyond its capacity it answers `S +`, below zero by more than a digit `S -`. The simulated pan is always
still: `S` and `SI` answer alike."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

from .pty import PtyDevice

READABILITY_MG = 0.01
CAPACITY_MG = 220_000.0  # a 220 g analytical balance
SERIAL_NUMBER = "B912345678"


class SicsBalanceSim:
    def __init__(self, path: str | Path, mass_mg: Callable[[], float]) -> None:
        self.mass_mg = mass_mg  # the liquid's true mass on the pan
        self.zero_mg = 0.0
        self.received: list[str] = []
        self._buf = b""
        self._lock = threading.Lock()
        self.pty = PtyDevice(path, self._on_bytes, name="balance")

    def _on_bytes(self, data: bytes) -> None:
        with self._lock:
            self._buf += data
            while b"\r\n" in self._buf:
                line, self._buf = self._buf.split(b"\r\n", 1)
                self.pty.write(self._answer(line) + b"\r\n")

    def _answer(self, raw: bytes) -> bytes:
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            return b"ET"
        self.received.append(line)
        if line in ("S", "SI"):
            mass = self.mass_mg()
            net = round((mass - self.zero_mg) / READABILITY_MG) * READABILITY_MG
            if mass > CAPACITY_MG:
                return b"S +"
            if net < -READABILITY_MG:
                return b"S -"
            return f"S S {net / 1000:11.5f} g".encode()
        if line == "Z":
            self.zero_mg = self.mass_mg()
            return b"Z A"
        if line in ("I4", "@"):
            return f'I4 A "{SERIAL_NUMBER}"'.encode()
        return b"ES"

    def close(self) -> None:
        self.pty.close()
