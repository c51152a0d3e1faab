"""A GY-33 module on a pty: A5/AA commands in, 5A 5A frames out at ~10 Hz, reading the world's vessel.

As the module does: continuous output is set by one command (0x80 | raw, lux, RGB bits) and stopped
only by `A5 80`; a query sends one frame and leaves the streaming alone; the setting outlives the host
closing its port (the module keeps it across power cycles); a command that arrives while the module is
still applying the previous configuration command (~100 ms) is lost.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..sensor import gy33_protocol as p
from .clock import STREAM_MIN_PERIOD_S, Clock
from .optics import SimSensor
from .pty import PtyDevice

REF_T_MS = 100.0  # a clear-water blank reads the sensor's reference counts at 100 ms


def colour_field(r: int, g: int, b: int, c: int) -> int:
    """The module's colour class as its 0x25 frame carries it: one bit set (see gy33_protocol.COLOUR_BITS)."""
    names = {v: k for k, v in p.COLOUR_BITS.items()}
    if c < 50:
        name = "black"
    elif min(r, g, b) > 0.8 * max(r, g, b):
        name = "white"
    elif r > 1.5 * b and g > 1.5 * b and abs(r - g) < 0.3 * max(r, g):
        name = "yellow"
    else:
        name = ("red", "green", "blue")[int(np.argmax([r, g, b]))]
    return 1 << names[name]


class Gy33Sim:
    def __init__(self, path: str | Path, transmission: Callable[[], np.ndarray], sensor: SimSensor,
                 clock: Clock, min_period_s: float = STREAM_MIN_PERIOD_S) -> None:
        self.transmission, self.sensor, self.clock = transmission, sensor, clock
        self.min_period_s = min_period_s  # wall-time floor between frames
        self.integration_ms = 100.0
        self.led_level = 3  # the module's power-on LED setting (0x63)
        self.mode: int | None = None  # the continuous-output bits (OUT_RAW | OUT_LUX | OUT_RGB), None: silent
        self.address = 0x5A  # its 7-bit I2C address
        self.dropped = 0  # commands lost because they came within the settling time of the previous one
        self._busy_until = -1.0
        self.white: np.ndarray | None = None
        self.bad_commands = 0
        self.silent = False  # injected: the module stops sending
        self.corrupt = 0  # injected: this many next frames go out with a wrong checksum
        self.commands: list[int] = []  # every valid command byte, for tests
        self._buf = bytearray()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.pty = PtyDevice(path, self._on_bytes, name="gy33")
        threading.Thread(target=self._stream, name="gy33-sim", daemon=True).start()

    def _on_bytes(self, data: bytes) -> None:
        self._buf += data
        while len(self._buf) >= 3:
            head, cmd, chk = self._buf[0], self._buf[1], self._buf[2]
            if head not in (0xA5, p.ADDRESS_HEADER) or (head + cmd) & 0xFF != chk:
                del self._buf[:1]  # not a command: resynchronise on the next header
                self.bad_commands += 1
                continue
            del self._buf[:3]
            now = self.clock.now()
            if now < self._busy_until:  # still applying the last configuration command
                self.dropped += 1
                continue
            self.commands.append(cmd)
            if head == p.ADDRESS_HEADER:
                self._address_command(cmd)
            else:
                self._command(cmd)
            if not (p.QUERY_RAW <= cmd <= p.QUERY_RGB):
                self._busy_until = now + p.CONFIG_GAP_S

    def _address_command(self, cmd: int) -> None:
        if cmd == p.QUERY_ADDRESS:
            threading.Thread(target=self._send, args=(p.ADDRESS,), daemon=True).start()
        elif cmd <= 0x7F:
            self.address = cmd
        else:
            self.bad_commands += 1

    def _command(self, cmd: int) -> None:
        if cmd & 0xF8 == p.OUTPUT:
            self.mode = (cmd & 0x07) or None
        elif cmd in (p.QUERY_RAW, p.QUERY_LUX, p.QUERY_RGB):
            kind = {p.QUERY_RAW: p.RAW, p.QUERY_LUX: p.LUX, p.QUERY_RGB: p.RGB}[cmd]
            threading.Thread(target=self._send, args=(kind,), daemon=True).start()
        elif cmd == p.SAVE_LED:
            pass
        elif cmd in p.INTEGRATION_MS:
            self.integration_ms = p.INTEGRATION_MS[cmd]
        elif p.LED_BASE <= cmd <= p.LED_BASE + 10:
            self.led_level = cmd - p.LED_BASE
        elif cmd == p.WHITE_BALANCE:
            self.white = np.maximum(self.raw()[:3], 1)
        elif cmd in (p.BAUD_9600, p.BAUD_115200):
            pass  # a pty has no baud rate
        else:
            self.bad_commands += 1

    def raw(self) -> np.ndarray:
        """R, G, B, C counts now (the LED's brightness scales the light; level 10 is off)."""
        light = (10 - self.led_level) / 10
        mean = self.sensor.expected(self.transmission() if light > 0 else None) * light
        return self.sensor.observe(mean, self.integration_ms / REF_T_MS, 1.0, p.full_scale(self.integration_ms))

    def frame(self, kind: int) -> bytes:
        r, g, b, c = (int(v) for v in self.raw())
        if kind == p.RAW:
            return p.frame(p.RAW, b"".join(v.to_bytes(2, "big") for v in (r, g, b, c)))
        if kind == p.LUX:
            lux = max(0, round(-0.32466 * r + 1.57837 * g - 0.73191 * b))  # the TAOS DN25 fit
            ct = round(3810 * b / max(r, 1) + 1391)
            fields = (lux, ct, colour_field(r, g, b, c))
            return p.frame(p.LUX, b"".join(min(v, 65535).to_bytes(2, "big") for v in fields))
        if kind == p.ADDRESS:
            return p.frame(p.ADDRESS, bytes([self.address << 1 & 0xFF]))  # the 8-bit form
        white = self.white if self.white is not None else np.full(3, p.full_scale(self.integration_ms) * 0.6)
        rgb = np.clip(np.round(np.array([r, g, b]) / white * 255), 0, 255).astype(int)
        return p.frame(p.RGB, bytes(int(v) for v in rgb))

    def _write(self, data: bytes) -> None:
        if self.silent:
            return
        if self.corrupt > 0:
            self.corrupt -= 1
            data = data[:-1] + bytes([(data[-1] + 1) & 0xFF])
        self.pty.write(data)

    def _send(self, kind: int) -> None:
        self.clock.sleep(self.integration_ms / 1000)
        with self._lock:  # whole frames: never interleaved with the stream's
            self._write(self.frame(kind))

    def _stream(self) -> None:
        while not self._stop.is_set():
            mode = self.mode
            if mode is None:
                self._stop.wait(0.02)
                continue
            t0 = time.monotonic()
            self.clock.sleep(max(self.integration_ms, 100.0) / 1000, self._stop)  # ~10 Hz at most
            with self._lock:
                if self.mode == mode:
                    for bit, kind in ((p.OUT_RAW, p.RAW), (p.OUT_LUX, p.LUX), (p.OUT_RGB, p.RGB)):
                        if mode & bit:
                            self._write(self.frame(kind))
            self._stop.wait(max(0.0, self.min_period_s - (time.monotonic() - t0)))

    def close(self) -> None:
        self._stop.set()
        self.pty.close()
