"""AS7341 on I2C (smbus2 on a Pi): power-on, ATIME/ASTEP/gain, and the two SMUX passes for F1-F8.

Six ADCs serve ten channels, so each reading is two integrations: F1-F4 + Clear + NIR, then F5-F8 +
Clear + NIR, each after writing 20 routing bytes to the SMUX RAM (Adafruit's AS7341 driver's tables),
one register at a time as every reference driver does. The LED is driven only when CONFIG's LED_SEL
gives the LED driver the LDR pin and the LED register's LED_ACT is set; both sit in the register bank
reached with CFG0.REG_BANK. Facts and their sources: docs/devices.md.
"""

from __future__ import annotations

import time
from typing import Any

from ...shared.errors import BadInput, DeviceError
from .bridge_protocol import CHANNELS, GAINS, WAVELENGTHS
from .driver import PolledSensor
from .reading import Reading

ADDRESS = 0x39
ENABLE, ATIME, WHOAMI, ASTATUS, CH0, STATUS2 = 0x80, 0x81, 0x92, 0x94, 0x95, 0xA3
CFG0, CFG1, CFG6, ASTEP, CONFIG, LED = 0xA9, 0xAA, 0xAF, 0xCA, 0x70, 0x74
PON, SP_EN, SMUXEN = 0x01, 0x02, 0x10
AVALID = 0x40
ASAT = 0x80  # ASTATUS: analog or digital saturation in this measurement
ASAT_DIGITAL, ASAT_ANALOG = 0x10, 0x08  # STATUS2
REG_BANK = 0x10  # CFG0: registers 0x60-0x74 are reached with this bit set
LED_SEL = 0x08  # CONFIG: the LED driver takes the LDR pin
LED_ACT = 0x80  # LED: the LED is on (bits 6:0: current = 4 + 2 n mA)
SMUX_WRITE = 2 << 3  # CFG6 SMUX_CMD: write the configuration from RAM
WHOAMI_ID = 0b001001

# Routing bytes for registers 0x00..0x13: each nibble puts one photodiode on ADC n-1 (0 = off).
SMUX_F1_F4 = bytes([0x30, 0x01, 0x00, 0x00, 0x00, 0x42, 0x00, 0x00, 0x50, 0x00,
                    0x00, 0x00, 0x20, 0x04, 0x00, 0x30, 0x01, 0x50, 0x00, 0x06])
SMUX_F5_F8 = bytes([0x00, 0x00, 0x00, 0x40, 0x02, 0x00, 0x10, 0x03, 0x50, 0x10,
                    0x03, 0x00, 0x00, 0x00, 0x24, 0x00, 0x00, 0x50, 0x00, 0x06])


class As7341I2c(PolledSensor):
    name = "as7341"
    integrations = 2  # F1-F4 + Clear + NIR, then F5-F8 + Clear + NIR

    def __init__(self, bus: Any, atime: int = 100, astep: int = 999, gain_index: int = 8, led_ma: int = 10,
                 address: int = ADDRESS, timeout_s: float = 2.0) -> None:
        super().__init__()
        for field, v, hi in (("atime", atime, 255), ("astep", astep, 65534), ("gain_index", gain_index, 10)):
            if not 0 <= v <= hi:
                raise BadInput(f"{field}: must be 0..{hi}, got {v}", field=field)
        if atime == 0 and astep == 0:  # the datasheet forbids both zero (no integration at all)
            raise BadInput("atime, astep: must not both be 0 (the AS7341 datasheet forbids it)", field="atime")
        if not 4 <= led_ma <= 258 or led_ma % 2:
            raise BadInput(f"led_ma: the LED current is 4..258 mA in steps of 2, got {led_ma}", field="led_ma")
        self.bus, self.address, self.timeout_s = bus, address, timeout_s
        self.atime, self.astep, self.gain_index, self.led_ma = atime, astep, gain_index, led_ma
        self.seq = 0
        self._flags: set[str] = set()  # the saturation the chip reported during this reading's passes

    @property
    def integration_ms(self) -> float:
        return (self.atime + 1) * (self.astep + 1) * 2.78e-3

    @property
    def full_scale(self) -> int:
        return min(65535, (self.atime + 1) * (self.astep + 1))

    def _w(self, reg: int, value: int) -> None:
        self.bus.write_byte_data(self.address, reg, value)

    def _r(self, reg: int) -> int:
        return self.bus.read_byte_data(self.address, reg)

    def _wait(self, what: str, done) -> None:
        deadline = time.monotonic() + self.timeout_s + self.integration_ms / 1000
        while not done():
            if time.monotonic() > deadline:
                raise DeviceError(f"AS7341: {what} did not happen within {self.timeout_s:g} s")
            time.sleep(0.001)

    def open(self) -> None:
        try:
            who = self._r(WHOAMI)
        except OSError as exc:
            raise DeviceError(f"AS7341: no answer at 0x{self.address:02X} ({exc})") from exc
        if who >> 2 != WHOAMI_ID:
            raise DeviceError(f"AS7341: WHOAMI reads 0x{who:02X}, expected bits 7:2 = 0b001001")
        self.identity = f"AS7341, WHOAMI 0x{who:02X}"
        self._w(ENABLE, PON)
        self._w(ATIME, self.atime)
        self.bus.write_i2c_block_data(self.address, ASTEP, [self.astep & 0xFF, self.astep >> 8])
        self._w(CFG1, self.gain_index)
        self.light(True)

    def close(self) -> None:
        super().close()
        try:
            self.light(False)
            self._w(ENABLE, 0)
        except (OSError, DeviceError):
            pass

    def light(self, on: bool) -> None:
        self._w(CFG0, REG_BANK)
        try:
            self._w(CONFIG, self._r(CONFIG) | LED_SEL)
            self._w(LED, (LED_ACT | (self.led_ma - 4) // 2) if on else 0)
        finally:
            self._w(CFG0, 0)

    def _pass(self, routing: bytes) -> list[int]:
        self._w(ENABLE, PON)  # SP_EN off while the SMUX is rewritten
        self._w(CFG6, SMUX_WRITE)
        for reg, value in enumerate(routing):  # the RAM one register at a time, as the references write it
            self._w(reg, value)
        self._w(ENABLE, PON | SMUXEN)
        self._wait("the SMUX write", lambda: not self._r(ENABLE) & SMUXEN)
        self._w(ENABLE, PON | SP_EN)
        status2 = 0

        def valid() -> int:
            nonlocal status2
            status2 = self._r(STATUS2)
            return status2 & AVALID

        self._wait("a spectral measurement (AVALID)", valid)
        # ASTATUS and the six ADCs in one burst, as the datasheet recommends: reading ASTATUS latches them.
        raw = bytes(self.bus.read_i2c_block_data(self.address, ASTATUS, 13))
        self._flags |= {f for f, bit in (("digital", ASAT_DIGITAL), ("analog", ASAT_ANALOG)) if status2 & bit}
        if raw[0] & ASAT and not self._flags:
            self._flags.add("analog or digital")  # ASTATUS says so without STATUS2 saying which
        return [int.from_bytes(raw[i:i + 2], "little") for i in range(1, 13, 2)]

    def read(self) -> Reading:
        self._flags = set()
        low = self._pass(SMUX_F1_F4)  # F1 F2 F3 F4 Clear NIR
        high = self._pass(SMUX_F5_F8)  # F5 F6 F7 F8 Clear NIR
        self._w(ENABLE, PON)
        self.seq += 1
        counts = (*low[:4], *high[:4], high[4], high[5])
        return Reading("as7341", self.seq, tuple(CHANNELS), tuple(WAVELENGTHS), counts, self.integration_ms,
                       GAINS[self.gain_index], self.full_scale, flags=tuple(sorted(self._flags)))
