"""Relay boards behind one interface: LCUS-1/2/4/8 (CH340 serial frames) and SainSmart FT245R (bit-bang)."""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod

import serial

from ...shared.errors import BadInput, DeviceError
from ...shared.serialport import open_serial


def lcus_frame(channel: int, on: bool) -> bytes:
    """[0xA0, channel, op, checksum]: relay 1 on = A0 01 01 A2."""
    if not 1 <= channel <= 8:
        raise BadInput(f"channel: LCUS channels are 1..8, got {channel}", field="channel")
    op = 1 if on else 0
    return bytes([0xA0, channel, op, (0xA0 + channel + op) & 0xFF])


class RelayBoard(ABC):
    def __init__(self, channels: int) -> None:
        self.channels = channels
        self.state: dict[int, bool] = dict.fromkeys(range(1, channels + 1), False)
        self.lock = threading.Lock()

    def _check(self, channel: int) -> None:
        if channel not in self.state:
            raise BadInput(f"channel: {channel} is not on this {self.channels}-channel board", field="channel")

    def set(self, channel: int, on: bool) -> None:
        self._check(channel)
        with self.lock:
            self._write(channel, on)
            self.state[channel] = on

    def all_off(self) -> None:
        """Every channel OFF, whatever we believe its state is (safe on start, stop, e-stop)."""
        with self.lock:
            self._all_off()
            for ch in self.state:
                self.state[ch] = False

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    @abstractmethod
    def _write(self, channel: int, on: bool) -> None: ...

    def _all_off(self) -> None:
        for ch in self.state:
            self._write(ch, False)


class LcusBoard(RelayBoard):
    def __init__(self, port: str, channels: int = 8, open_timeout: float = 10.0) -> None:
        super().__init__(channels)
        self.port = port
        self.open_timeout = open_timeout
        self._ser: serial.Serial | None = None

    def open(self) -> None:
        self._ser = open_serial(self.port, 9600, "relay board", timeout=0.2, open_timeout=self.open_timeout,
                                write_timeout=1)

    def close(self) -> None:
        if self._ser is not None:
            self._ser.close()
            self._ser = None

    def _write(self, channel: int, on: bool) -> None:
        if self._ser is None:
            raise DeviceError("relay board is not open")
        try:
            self._ser.write(lcus_frame(channel, on))
            self._ser.flush()
        except serial.SerialException as exc:
            raise DeviceError(f"relay board link failed: {exc}") from exc

    def query(self) -> dict[int, bool]:
        """0xFF status query; the first reply can be stale, so it is asked twice."""
        assert self._ser is not None
        with self.lock:
            text = ""
            for _ in range(2):
                self._ser.reset_input_buffer()
                self._ser.write(b"\xff")
                time.sleep(0.05)
                text = self._ser.read(self._ser.in_waiting or 1).decode("ascii", "replace")
                deadline = time.monotonic() + 0.5
                while text.count("\n") < self.channels and time.monotonic() < deadline:
                    text += self._ser.read(64).decode("ascii", "replace")
        out = {}
        for line in text.splitlines():
            if line.startswith("CH") and ":" in line:
                ch, val = line[2:].split(":", 1)
                out[int(ch)] = val.strip().upper() == "ON"
        return out


class Ft245rBoard(RelayBoard):
    """SainSmart FT245R boards: one byte sets every relay (async bit-bang through pyftdi)."""

    def __init__(self, url: str, channels: int = 8, bit_map: dict[int, int] | None = None) -> None:
        super().__init__(channels)
        self.url = url
        self.bit_map = bit_map or {ch: ch - 1 for ch in range(1, channels + 1)}
        self._gpio = None

    def open(self) -> None:
        try:
            from pyftdi.gpio import GpioAsyncController  # optional extra: rainbot[ftdi]
        except ImportError as exc:
            raise DeviceError("the FT245R driver needs pyftdi: pip install 'rainbot[ftdi]'") from exc
        self._gpio = GpioAsyncController()
        self._gpio.configure(self.url, direction=0xFF, initial=0x00)  # energise nothing while initialising

    def close(self) -> None:
        if self._gpio is not None:
            self._gpio.close()
            self._gpio = None

    def byte_for(self, state: dict[int, bool]) -> int:
        return sum(1 << self.bit_map[ch] for ch, on in state.items() if on)

    def _write(self, channel: int, on: bool) -> None:
        if self._gpio is None:
            raise DeviceError("FT245R board is not open")
        new = dict(self.state, **{channel: on})  # type: ignore[arg-type]
        self._gpio.write(self.byte_for(new))

    def _all_off(self) -> None:
        if self._gpio is not None:
            self._gpio.write(0x00)


def make_board(cfg) -> RelayBoard:  # cfg: PipetteConfig
    if cfg.driver == "ft245r":
        return Ft245rBoard(cfg.ftdi_url, cfg.board_channels, cfg.ft245r_bits())
    return LcusBoard(cfg.port, cfg.board_channels)
