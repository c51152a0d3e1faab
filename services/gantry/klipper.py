"""Klipper over a serial tty or klippy's pty: one line out, read until `ok`; M112 from any thread."""

from __future__ import annotations

import threading
import time

import serial

from ...shared.errors import DeviceError, EStopped
from ...shared.serialport import open_serial
from .driver import PrinterDriver

_STATE = "// Klipper state: "


class KlipperDriver(PrinterDriver):
    def __init__(self, port: str, baudrate: int = 250000, open_timeout: float = 10.0) -> None:
        super().__init__()
        self.port = port
        self.baudrate = baudrate
        self.open_timeout = open_timeout
        self._ser: serial.Serial | None = None
        self._cmd_lock = threading.Lock()  # one command in flight (klippy's flow control)
        self._write_lock = threading.Lock()  # M112 may interleave between, never inside, writes
        self._stopped = threading.Event()

    def open(self) -> None:
        self._ser = open_serial(self.port, self.baudrate, "printer", timeout=0.05, open_timeout=self.open_timeout,
                                write_timeout=2)
        self._ser.reset_input_buffer()

    def close(self) -> None:
        if self._ser is not None:
            self._ser.close()
            self._ser = None

    def _write(self, line: str) -> None:
        if self._ser is None:
            raise DeviceError("printer port is not open")
        with self._write_lock:
            self._ser.write((line + "\n").encode("ascii"))
        self._log("tx", line)

    def _read_until_ok(self, timeout: float) -> tuple[list[str], str | None]:
        assert self._ser is not None
        info: list[str] = []
        error: str | None = None
        deadline = time.monotonic() + timeout
        while True:
            if self._stopped.is_set():
                raise EStopped("printer emergency-stopped (M112)")
            raw = self._ser.readline()
            if not raw:
                if time.monotonic() > deadline:
                    raise DeviceError(f"printer did not answer 'ok' within {timeout:g} s")
                continue
            line = raw.decode("ascii", "replace").strip()
            if not line:
                continue
            self._log("rx", line)
            if line.startswith(_STATE):
                self.state = line[len(_STATE):].strip().lower()
            if line == "ok" or line.startswith("ok "):
                return info, error
            if line.startswith("!! ") and error is None:
                error = line[3:]
            elif line.startswith("//"):
                info.append(line[2:].strip())
            else:
                info.append(line)

    def run(self, lines: list[str], timeout: float) -> list[str]:
        out: list[str] = []
        with self._cmd_lock:
            for line in lines:
                if self._stopped.is_set():
                    raise EStopped("printer emergency-stopped (M112)")
                try:
                    self._write(line)
                    info, error = self._read_until_ok(timeout)
                except serial.SerialException as exc:
                    raise DeviceError(f"printer link failed: {exc}") from exc
                if error is not None:
                    raise DeviceError(f"Klipper: {error} (after {line!r})", code="printer")
                out.extend(info)
        return out

    def emergency_stop(self) -> None:
        self._stopped.set()
        self._write("M112")

    def printer_state(self) -> str:
        info = self.run(["STATUS"], timeout=2.0)
        for line in info:
            if line.startswith("Klipper state: "):
                self.state = line.split(":", 1)[1].strip().lower()
        return "startup" if self.state in ("disconnect", "startup", "not ready") else self.state

    def position(self) -> tuple[float, float, float]:
        for line in self.run(["M114"], timeout=2.0):
            if line.startswith("X:"):
                vals = dict(tok.split(":") for tok in line.split())
                return float(vals["X"]), float(vals["Y"]), float(vals["Z"])
        raise DeviceError("M114 gave no position line")

    def _restart(self) -> None:
        # Drop what the shutdown left on the line, then restart; later commands are fresh.
        time.sleep(0.05)
        if self._ser is not None:
            self._ser.reset_input_buffer()
        self._stopped.clear()
        self.run(["FIRMWARE_RESTART"], timeout=5.0)
