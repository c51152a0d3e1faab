"""Driver for the AS7341 serial bridge (line protocol in bridge_protocol.py)."""

from __future__ import annotations

import threading

import serial

from ...shared.errors import DeviceError
from ...shared.serialport import open_serial
from .bridge_protocol import FrameError, parse_reading
from .driver import SensorDriver


class As7341Bridge(SensorDriver):
    name = "as7341"
    integrations = 2  # the bridge reads the chip as As7341I2c does: two integrations a reading

    def __init__(self, port: str, baudrate: int = 115200, open_timeout: float = 10.0) -> None:
        super().__init__()
        self.identity = "AS7341 behind its bridge (the bridge reads the chip, not this host)"
        self.port = port
        self.baudrate = baudrate
        self.open_timeout = open_timeout
        self._ser: serial.Serial | None = None
        self._acks: list[str] = []
        self._ack = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def open(self) -> None:
        self._ser = open_serial(self.port, self.baudrate, "AS7341 bridge", open_timeout=self.open_timeout)
        self._thread = threading.Thread(target=self._reader, name="as7341-reader", daemon=True)
        self._thread.start()

    def light(self, on: bool) -> None:
        self.command(f"LED {int(on)}")

    def stream(self, on: bool) -> None:
        self.command(f"STREAM {int(on)}", timeout=2.0 if on else 0.5)

    def close(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=2)
        if self._ser is not None:
            self._ser.close()
            self._ser = None

    def command(self, line: str, timeout: float = 2.0) -> None:
        """Send one command and wait for its OK (ERR raises)."""
        if self._ser is None:
            raise DeviceError("AS7341 bridge is not open")
        with self._ack:
            self._acks.clear()
            try:
                self._ser.write((line + "\n").encode("ascii"))
            except (serial.SerialException, OSError) as exc:
                raise DeviceError(f"AS7341 bridge link failed: {exc}") from exc
            if not self._ack.wait_for(lambda: bool(self._acks), timeout):
                raise DeviceError(f"AS7341 bridge did not answer {line!r} within {timeout:g} s")
            ans = self._acks.pop(0)
        if ans.startswith("ERR"):
            raise DeviceError(f"AS7341 bridge refused {line!r}: {ans[4:]}")

    def _reader(self) -> None:
        assert self._ser is not None
        while not self._stop.is_set():
            try:
                raw = self._ser.readline()
            except (serial.SerialException, OSError) as exc:
                self.last_error = f"link failed: {exc}"
                self._stop.wait(0.2)
                continue
            if not raw:
                continue
            text = raw.decode("ascii", "replace").strip()
            if not text:
                continue
            if text in ("OK",) or text.startswith("ERR"):
                with self._ack:
                    self._acks.append(text)
                    self._ack.notify_all()
                continue
            try:
                reading = parse_reading(text)
            except FrameError as exc:  # counted and reported; the next line resynchronises
                self._bad(str(exc))
                continue
            self._emit(reading.reading())
