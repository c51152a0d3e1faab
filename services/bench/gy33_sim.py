"""A GY-33 module on a pty: A5 commands in, 5A 5A frames out at ~10 Hz, reading the world's vessel."""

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


class Gy33Sim:
    def __init__(self, path: str | Path, transmission: Callable[[], np.ndarray], sensor: SimSensor,
                 clock: Clock, min_period_s: float = STREAM_MIN_PERIOD_S) -> None:
        self.transmission, self.sensor, self.clock = transmission, sensor, clock
        self.min_period_s = min_period_s  # wall-time floor between frames
        self.integration_ms = 100.0
        self.led_level = 0
        self.mode: int | None = None  # CONTINUOUS_RAW / CONTINUOUS_RGB while streaming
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
            if self._buf[0] != 0xA5 or (0xA5 + self._buf[1]) & 0xFF != self._buf[2]:
                del self._buf[:1]  # not a command: resynchronise on the next 0xA5
                self.bad_commands += 1
                continue
            cmd = self._buf[1]
            del self._buf[:3]
            self.commands.append(cmd)
            self._command(cmd)

    def _command(self, cmd: int) -> None:
        if cmd in (p.CONTINUOUS_RAW, p.CONTINUOUS_RGB):
            self.mode = cmd
        elif cmd in (p.QUERY_RAW, p.QUERY_LUX, p.QUERY_RGB):
            self.mode = None  # a query ends continuous output
            kind = {p.QUERY_RAW: p.RAW, p.QUERY_LUX: p.LUX, p.QUERY_RGB: p.RGB}[cmd]
            threading.Thread(target=self._send, args=(kind,), daemon=True).start()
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
            cls = 1 + int(np.argmax([r, g, b]))
            return p.frame(p.LUX, b"".join(min(v, 65535).to_bytes(2, "big") for v in (lux, ct, cls)))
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
        with self._lock:
            self.clock.sleep(self.integration_ms / 1000)
            self._write(self.frame(kind))

    def _stream(self) -> None:
        while not self._stop.is_set():
            mode = self.mode
            if mode is None:
                self._stop.wait(0.02)
                continue
            t0 = time.monotonic()
            with self._lock:
                self.clock.sleep(max(self.integration_ms, 100.0) / 1000, self._stop)  # ~10 Hz at most
                if self.mode == mode:
                    self._write(self.frame(p.RAW if mode == p.CONTINUOUS_RAW else p.RGB))
            self._stop.wait(max(0.0, self.min_period_s - (time.monotonic() - t0)))

    def close(self) -> None:
        self._stop.set()
        self.pty.close()
