"""TCS34725 directly on I2C (smbus2 on a Pi): power-on, ATIME, gain, and C/R/G/B counts.

Every register access carries the command bit (0x80); block reads add auto-increment (0x20).
"""

from __future__ import annotations

import time
from typing import Any

from ...shared.errors import BadInput, DeviceError
from . import gy33_protocol
from .driver import PolledSensor
from .reading import Reading

ADDRESS = 0x29
CMD, AUTO_INC = 0x80, 0x20
ENABLE, ATIME, CONTROL, ID, STATUS, CDATA = 0x00, 0x01, 0x0F, 0x12, 0x13, 0x14
PON, AEN, AIEN, AVALID = 0x01, 0x02, 0x10, 0x01
IDS = (0x44, 0x4D, 0x10)  # TCS34721/5, TCS34723/7, and the 0x10 variant Adafruit's driver accepts
GAINS = (1.0, 4.0, 16.0, 60.0)


class Tcs34725(PolledSensor):
    name = "tcs34725"

    def __init__(self, bus: Any, integration_ms: float = 100.8, gain_index: int = 0, address: int = ADDRESS,
                 timeout_s: float = 2.0) -> None:
        super().__init__()
        self.bus, self.address, self.timeout_s = bus, address, timeout_s
        self.atime = self.atime_for(integration_ms)
        if not 0 <= gain_index < len(GAINS):
            raise BadInput(f"gain_index: must be 0..{len(GAINS) - 1} ({'/'.join(f'{g:g}x' for g in GAINS)})",
                           field="gain_index")
        self.gain_index = gain_index
        self.seq = 0
        self._led_bits = 0

    @staticmethod
    def atime_for(integration_ms: float) -> int:
        cycles = round(integration_ms / 2.4)
        if not 1 <= cycles <= 256:
            raise BadInput(f"integration_ms: {integration_ms:g} is outside 2.4-614.4 ms", field="integration_ms")
        return 256 - cycles

    @property
    def integration_ms(self) -> float:
        return 2.4 * (256 - self.atime)

    def _w(self, reg: int, value: int) -> None:
        self.bus.write_byte_data(self.address, CMD | reg, value)

    def _r(self, reg: int) -> int:
        return self.bus.read_byte_data(self.address, CMD | reg)

    def open(self) -> None:
        try:
            chip = self._r(ID)
        except OSError as exc:
            raise DeviceError(f"TCS34725: no answer at 0x{self.address:02X} ({exc})") from exc
        if chip not in IDS:
            raise DeviceError(f"TCS34725: ID register reads 0x{chip:02X}, expected one of "
                              + ", ".join(f"0x{i:02X}" for i in IDS))
        self.identity = f"TCS34725 family, ID register 0x{chip:02X}"
        self._w(ATIME, self.atime)
        self._w(CONTROL, self.gain_index)
        self._w(ENABLE, PON)
        time.sleep(0.003)  # the oscillator needs 2.4 ms after PON before AEN
        self._w(ENABLE, PON | AEN)

    def close(self) -> None:
        super().close()
        try:
            self._w(ENABLE, 0)  # sleep
        except OSError:
            pass

    def light(self, on: bool) -> None:
        # The breakout's LED pin wired to INT (Adafruit's scheme): enabling the interrupt turns the LED off.
        self._led_bits = 0 if on else AIEN
        self._w(ENABLE, PON | AEN | self._led_bits)

    def read(self) -> Reading:
        # AVALID stays set once any cycle completed: restart the ADC so this reading is one fresh integration.
        self._w(ENABLE, PON | self._led_bits)
        self._w(ENABLE, PON | AEN | self._led_bits)
        deadline = time.monotonic() + self.timeout_s + self.integration_ms / 1000
        while not self._r(STATUS) & AVALID:
            if time.monotonic() > deadline:
                raise DeviceError(f"TCS34725: no valid data within {self.timeout_s:g} s (STATUS AVALID never set)")
            time.sleep(0.001)
        raw = bytes(self.bus.read_i2c_block_data(self.address, CMD | AUTO_INC | CDATA, 8))
        c, r, g, b = (int.from_bytes(raw[i:i + 2], "little") for i in range(0, 8, 2))
        self.seq += 1
        fs = gy33_protocol.full_scale(self.integration_ms)
        return Reading("tcs34725", self.seq, gy33_protocol.CHANNELS, gy33_protocol.WAVELENGTHS, (r, g, b, c),
                       self.integration_ms, GAINS[self.gain_index], fs, gy33_protocol.saturates_at(self.integration_ms))
