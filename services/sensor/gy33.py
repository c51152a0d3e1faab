"""GY-33 over UART (pyserial): continuous raw frames become readings; settings by command bytes."""

from __future__ import annotations

import threading
import time

import serial

from ...shared.errors import BadInput, DeviceError
from ...shared.serialport import open_serial
from . import gy33_protocol as p
from .driver import SensorDriver
from .reading import Reading

LED_ON_LEVEL = 0  # brightest


class Gy33(SensorDriver):
    name = "gy33"
    min_period_ms = 100.0  # the module sends ~10 Hz at most (docs/devices.md)

    def __init__(self, port: str, baudrate: int = 9600, integration_ms: float = 100.0,
                 open_timeout: float = 10.0) -> None:
        super().__init__()
        self.identity = "GY-33 module (its MCU keeps the TCS34725's ID register to itself)"
        if integration_ms not in p.INTEGRATION:
            raise BadInput(f"sensor.gy33_integration_ms: {integration_ms:g} is not one of the module's "
                           f"{', '.join(f'{k:g}' for k in p.INTEGRATION)} ms", field="sensor.gy33_integration_ms")
        self.port, self.baudrate, self.open_timeout = port, baudrate, open_timeout
        self.integration_ms = integration_ms
        self.parser = p.FrameParser()
        self.seq = 0
        self.last_lux: tuple[int, int, list[str]] | None = None  # lux, colour temperature K, colour classes
        self.last_rgb: tuple[int, ...] | None = None
        self._ser: serial.Serial | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._wlock = threading.Lock()

    def open(self) -> None:
        self._ser = open_serial(self.port, self.baudrate, "GY-33", open_timeout=self.open_timeout)
        self._thread = threading.Thread(target=self._reader, name="gy33-reader", daemon=True)
        self._thread.start()
        self.configure(p.command(p.STOP))  # it may still stream from its last power-up (the setting persists)
        self.configure(p.command(p.INTEGRATION[self.integration_ms]))
        self.light(True)

    def configure(self, cmd: bytes) -> None:
        """One configuration command, then the ~100 ms the module needs before it takes the next."""
        self.send(cmd)
        time.sleep(p.CONFIG_GAP_S)

    def close(self) -> None:
        if self._ser is not None:
            try:
                self.send(p.command(p.STOP))  # or it keeps streaming, now and after its next power-up
            except DeviceError:
                pass
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        if self._ser is not None:
            self._ser.close()
            self._ser = None

    def send(self, data: bytes) -> None:
        if self._ser is None:
            raise DeviceError("GY-33 is not open")
        try:
            with self._wlock:
                self._ser.write(data)
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(f"GY-33 link failed: {exc}") from exc

    def light(self, on: bool) -> None:
        self.configure(p.led(LED_ON_LEVEL if on else 10))

    def stream(self, on: bool) -> None:
        self.configure(p.command(p.CONTINUOUS_RAW if on else p.STOP))

    def set_integration(self, ms: float) -> None:
        if ms not in p.INTEGRATION:
            raise BadInput(f"integration_ms: {ms:g} is not one of {', '.join(f'{k:g}' for k in p.INTEGRATION)}",
                           field="integration_ms")
        self.configure(p.command(p.INTEGRATION[ms]))
        self.integration_ms = ms

    def _reader(self) -> None:
        while not self._stop.is_set():
            ser = self._ser
            if ser is None:
                return
            try:
                data = ser.read(ser.in_waiting or 1)
            except (serial.SerialException, OSError) as exc:
                self.last_error = f"link failed: {exc}"
                self._stop.wait(0.2)
                continue
            if not data:
                continue
            for f in self.parser.feed(data):
                self._on_frame(f)
            while self.bad_frames < self.parser.bad_frames:
                self._bad(self.parser.last_error or "bad frame")

    def _on_frame(self, f: p.Frame) -> None:
        if f.kind == p.RAW:
            self.seq += 1
            self._emit(Reading("gy33", self.seq, p.CHANNELS, p.WAVELENGTHS, f.values(), self.integration_ms, 1.0,
                               p.full_scale(self.integration_ms), p.saturates_at(self.integration_ms)))
        elif f.kind == p.LUX:
            lux, kelvin, field = f.values()
            self.last_lux = (lux, kelvin, p.colours(field))
        elif f.kind == p.RGB:
            self.last_rgb = f.values()
