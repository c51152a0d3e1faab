"""An MT-SICS balance (Mettler Toledo's Standard Interface Command Set, level 0) over a serial line.

Each command is upper-case ASCII ending in CR LF, and is answered by one line (docs/devices.md, "Analytical
balance"):
`S` (the stable weight) as `S S <value> <unit>`, or `S I` (not executable now: busy, or no stability within
the balance's own time-out), `S +` (overload), `S -` (underload); `Z` (zero) as `Z A`, `Z I`, `Z +`, `Z -`;
`I4` (serial number) as `I4 A "<number>"`; any command the balance did not take as `ES` (syntax), `ET`
(transmission) or `EL` (logical). Anything else is a DeviceError naming the line."""

from __future__ import annotations

import math
import time
from typing import Any

from ...shared.errors import CommandTimeout, DeviceError
from ...shared.serialport import open_serial

TO_MG = {"kg": 1e6, "g": 1e3, "mg": 1.0, "ug": 1e-3}
GENERAL = {"ES": "did not recognise the command", "ET": "received it garbled (a transmission error)",
           "EL": "cannot carry it out (a logical error)"}
STATUS = {"I": "cannot do it now (busy, or no stable reading within its own time-out: draughts, vibration?)",
          "+": "is overloaded (more than its capacity on the pan)",
          "-": "is underloaded (the pan off, or zeroed with something on it)"}


class SicsBalance:
    def __init__(self, port: str, baudrate: int = 9600, timeout_s: float = 2.0, stable_s: float = 15.0,
                 serial: Any = None) -> None:
        self.port, self.baudrate, self.timeout_s, self.stable_s = port, baudrate, timeout_s, stable_s
        self.serial = serial
        self.serial_number: str | None = None

    def open(self) -> None:
        if self.serial is None:
            self.serial = open_serial(self.port, self.baudrate, "balance", timeout=0.05)
        self.serial.reset_input_buffer()
        self.serial_number = self.identify()

    def close(self) -> None:
        if self.serial is not None:
            self.serial.close()
            self.serial = None

    def identify(self) -> str:
        parts = self.ask("I4")
        if parts[:2] != ["I4", "A"] or len(parts) < 3:
            raise DeviceError(f"balance on {self.port}: 'I4' answered {' '.join(parts)!r}, not I4 A \"<serial>\"")
        return " ".join(parts[2:]).strip('"')

    def weigh_mg(self) -> float:
        """The stable net weight, in mg."""
        parts = self.ask("S", self.stable_s)
        if parts[:1] != ["S"] or len(parts) < 2:
            raise DeviceError(f"balance on {self.port}: 'S' answered {' '.join(parts)!r}")
        if parts[1] in STATUS:
            raise DeviceError(f"balance on {self.port} {STATUS[parts[1]]}")
        if parts[1] != "S" or len(parts) != 4:
            raise DeviceError(f"balance on {self.port}: 'S' answered {' '.join(parts)!r}, not S S <value> <unit>")
        value, unit = parts[2], parts[3]
        if unit not in TO_MG:
            raise DeviceError(f"balance on {self.port} weighs in {unit!r}: set it to g or mg ({', '.join(TO_MG)})")
        try:
            mass = float(value)
        except ValueError:
            raise DeviceError(f"balance on {self.port}: weight {value!r} is not a number") from None
        if not math.isfinite(mass):
            raise DeviceError(f"balance on {self.port}: weight {value!r} is not a number")
        return mass * TO_MG[unit]

    def zero(self) -> None:
        parts = self.ask("Z", self.stable_s)
        if parts[:1] == ["Z"] and len(parts) == 2 and parts[1] in STATUS:
            raise DeviceError(f"balance on {self.port} cannot zero: it {STATUS[parts[1]]}")
        if parts != ["Z", "A"]:
            raise DeviceError(f"balance on {self.port}: 'Z' answered {' '.join(parts)!r}, not Z A")

    def ask(self, command: str, wait_s: float = 0.0) -> list[str]:
        """Send one command; its answer line, split at spaces. General errors are DeviceErrors."""
        if self.serial is None:
            raise DeviceError(f"balance on {self.port}: not open")
        self.serial.write(command.encode("ascii") + b"\r\n")
        line = self._line(self.timeout_s + wait_s, command)
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError:
            raise DeviceError(f"balance on {self.port}: {command!r} answered bytes that are not ASCII: {line!r}") \
                from None
        parts = text.split()
        if not parts:
            raise DeviceError(f"balance on {self.port}: {command!r} answered an empty line")
        if parts[0] in GENERAL and len(parts) == 1:
            raise DeviceError(f"balance on {self.port} {GENERAL[parts[0]]}: {command!r}")
        return parts

    def _line(self, timeout_s: float, command: str) -> bytes:
        buf = b""
        deadline = time.monotonic() + timeout_s
        while not buf.endswith(b"\r\n"):
            if time.monotonic() > deadline:
                raise CommandTimeout(f"balance on {self.port}: no answer to {command!r} within {timeout_s:g} s"
                                     + (f" (had {buf!r})" if buf else ""))
            buf += self.serial.read(1)  # type: ignore[union-attr]
            if len(buf) > 256:
                raise DeviceError(f"balance on {self.port}: {command!r} answered more than a line: {buf[:60]!r}")
        return buf[:-2]
