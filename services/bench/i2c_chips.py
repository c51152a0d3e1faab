"""Register-level simulated I2C chips behind an SMBus-like object (the calls smbus2.SMBus offers).

The drivers in services/sensor talk to these exactly as to the real chips on a Pi's I2C bus:
command bits, auto-increment, power-on order, integration timing, and the AS7341's SMUX routing.
"""

from __future__ import annotations

import errno
from collections.abc import Callable

import numpy as np

from .clock import Clock
from .optics import SimSensor

Light = Callable[[bool], np.ndarray | None]  # lit? -> the vessel's transmission spectrum (None: no light)


class SimBus:
    """smbus2.SMBus's byte and block calls, routed to chips by address; an absent address is EREMOTEIO."""

    def __init__(self) -> None:
        self.chips: dict[int, Chip] = {}
        self.transactions = 0

    def attach(self, address: int, chip: Chip) -> None:
        self.chips[address] = chip

    def _chip(self, address: int) -> Chip:
        self.transactions += 1
        if address not in self.chips:
            raise OSError(errno.EREMOTEIO, f"no device at 0x{address:02X}")
        return self.chips[address]

    def read_byte_data(self, address: int, register: int) -> int:
        return self._chip(address).read(register, 1)[0]

    def write_byte_data(self, address: int, register: int, value: int) -> None:
        self._chip(address).write(register, [value & 0xFF])

    def read_i2c_block_data(self, address: int, register: int, length: int) -> list[int]:
        if not 1 <= length <= 32:
            raise OSError(errno.EINVAL, "SMBus block length must be 1..32")
        return self._chip(address).read(register, length)

    def write_i2c_block_data(self, address: int, register: int, data: list[int]) -> None:
        if not 1 <= len(data) <= 32:
            raise OSError(errno.EINVAL, "SMBus block length must be 1..32")
        self._chip(address).write(register, [d & 0xFF for d in data])

    def close(self) -> None:
        pass


class Chip:
    def read(self, register: int, n: int) -> list[int]:
        raise NotImplementedError

    def write(self, register: int, data: list[int]) -> None:
        raise NotImplementedError


class Tcs34725Chip(Chip):
    """TCS34725: 0x80 command bit, type bits 6:5 (00 repeated byte, 01 auto-increment)."""

    def __init__(self, light: Light, sensor: SimSensor, clock: Clock, chip_id: int = 0x44) -> None:
        self.light, self.sensor, self.clock = light, sensor, clock
        self.regs = bytearray(0x20)
        self.regs[0x01] = 0xFF  # ATIME reset value: 2.4 ms
        self.regs[0x12] = chip_id
        self._aen_t: float | None = None
        self._cycle = 0

    def _addr(self, command: int) -> tuple[int, bool]:
        if not command & 0x80:
            raise OSError(errno.EIO, "TCS34725: a register access without the command bit (0x80) is not acknowledged")
        kind = (command >> 5) & 0b11
        return command & 0x1F, kind == 0b01

    def integration_s(self) -> float:
        return 2.4e-3 * (256 - self.regs[0x01])

    def _update(self) -> None:
        """Complete integration cycles latch new C/R/G/B data and set AVALID."""
        en = self.regs[0x00]
        if not (en & 0x01 and en & 0x02) or self._aen_t is None:
            return
        cycle = int((self.clock.now() - self._aen_t) / self.integration_s())
        if cycle > self._cycle:
            self._cycle = cycle
            gain = (1.0, 4.0, 16.0, 60.0)[self.regs[0x0F] & 0b11]
            t_ms = self.integration_s() * 1000
            fs = min(65535, 1024 * (256 - self.regs[0x01]))
            lit = not en & 0x10  # the LED is on INT: the interrupt enabled turns it off
            ref = self.sensor.expected(self.light(lit))  # reference: 100.8 ms, 1x
            r, g, b, c = self.sensor.observe(ref, t_ms / 100.8, gain, fs).astype(int)
            for i, v in enumerate((c, r, g, b)):
                self.regs[0x14 + 2 * i:0x16 + 2 * i] = int(v).to_bytes(2, "little")
            self.regs[0x13] |= 0x01

    def read(self, register: int, n: int) -> list[int]:
        reg, auto = self._addr(register)
        self._update()
        if not auto:
            return [self.regs[reg]] * n
        return [self.regs[(reg + i) % 0x20] for i in range(n)]

    def write(self, register: int, data: list[int]) -> None:
        reg, auto = self._addr(register)
        for i, v in enumerate(data):
            r = (reg + i) % 0x20 if auto else reg
            if r in (0x12, 0x13) or r >= 0x14:
                continue  # read-only
            if r == 0x00:
                self._update()
                if v & 0x03 == 0x03 and (self._aen_t is None or not self.regs[0x00] & 0x02):
                    self._aen_t, self._cycle = self.clock.now(), 0
                    self.regs[0x13] &= ~0x01
                elif not v & 0x02:
                    self._aen_t = None
            self.regs[r] = v


# AS7341 SMUX RAM: (register, high nibble?) -> the photodiode it routes (each filter has two halves).
AS7341_PIXELS = {
    (0x00, True): "f3", (0x01, False): "f1", (0x03, True): "f8", (0x04, False): "f6", (0x05, True): "f4",
    (0x05, False): "f2", (0x06, True): "f5", (0x07, False): "f7", (0x08, True): "clear", (0x09, True): "f5",
    (0x0A, False): "f7", (0x0C, True): "f2", (0x0D, False): "f4", (0x0E, True): "f6", (0x0E, False): "f8",
    (0x0F, True): "f3", (0x10, False): "f1", (0x11, True): "clear", (0x13, False): "nir",
}
AS7341_CHANNELS = ["f1", "f2", "f3", "f4", "f5", "f6", "f7", "f8", "clear", "nir"]


class As7341Chip(Chip):
    """AS7341: ENABLE/SMUX/SP_EN sequencing, AVALID after (ATIME+1)(ASTEP+1) x 2.78 us, LED in bank 0x60
    (CONFIG.LED_SEL and LED.LED_ACT both needed)."""

    def __init__(self, light: Light, sensor: SimSensor, clock: Clock) -> None:
        self.light, self.sensor, self.clock = light, sensor, clock
        self.regs = bytearray(0x100)
        self.regs[0x92] = 0b001001 << 2
        self.regs[0xCA], self.regs[0xCB] = 0xE7, 0x03  # ASTEP 999
        self.regs[0xAA] = 9  # gain 256x (reset value)
        self.smux_ram = bytearray(20)
        self.routing: dict[int, list[str]] = {}  # ADC -> photodiodes (halves) summed into it
        self.smux_writes = 0
        self.smux_block_writes = 0  # multi-byte writes into the SMUX RAM (the references write it a byte at a time)
        self._sp_t: float | None = None
        self._latched = False
        self.analog_saturation = False  # a test fault: light beyond the ADCs' analog range at this gain

    @property
    def atime(self) -> int:
        return self.regs[0x81]

    @property
    def astep(self) -> int:
        return self.regs[0xCA] | self.regs[0xCB] << 8

    def integration_s(self) -> float:
        return (self.atime + 1) * (self.astep + 1) * 2.78e-6

    def led_on(self) -> bool:
        """Lit only when CONFIG.LED_SEL gives the LED driver the LDR pin and LED.LED_ACT is set."""
        return bool(self.regs[0x74] & 0x80) and bool(self.regs[0x70] & 0x08)

    def _apply_smux(self) -> None:
        self.routing = {}
        for (reg, high), pixel in AS7341_PIXELS.items():
            nib = (self.smux_ram[reg] >> 4) if high else (self.smux_ram[reg] & 0x0F)
            if 1 <= nib <= 6:
                self.routing.setdefault(nib - 1, []).append(pixel)
        self.smux_writes += 1

    def _measure(self) -> None:
        gain = 0.5 * 2 ** self.regs[0xAA] if self.regs[0xAA] <= 10 else 512.0
        t_ms = self.integration_s() * 1000
        fs = min(65535, (self.atime + 1) * (self.astep + 1))
        per_channel = self.sensor.expected(self.light(self.led_on()))  # at the defaults: ~281 ms, 128x
        halves = {ch: 0.5 * v for ch, v in zip(AS7341_CHANNELS, per_channel, strict=True)}
        halves["nir"] = per_channel[9]  # one NIR photodiode
        adc_ref = np.array([sum(halves[p] for p in self.routing.get(adc, [])) for adc in range(6)])
        counts = self.sensor.observe(adc_ref, t_ms / 280.78, gain / 128.0, fs).astype(int)
        for adc, v in enumerate(counts):
            self.regs[0x95 + 2 * adc:0x97 + 2 * adc] = int(v).to_bytes(2, "little")
        digital = bool((counts >= fs).any())
        # STATUS2: AVALID, ASAT_DIGITAL (a count reached full scale), ASAT_ANALOG; ASTATUS bit 7 either.
        self.regs[0xA3] |= 0x40 | (0x10 if digital else 0) | (0x08 if self.analog_saturation else 0)
        self.regs[0x94] = 0x80 if digital or self.analog_saturation else 0

    def _update(self) -> None:
        if self._sp_t is not None and not self.regs[0xA3] & 0x40 and \
                self.clock.now() - self._sp_t >= self.integration_s():
            self._measure()

    def read(self, register: int, n: int) -> list[int]:
        self._update()
        out = []
        for i in range(n):
            r = (register + i) & 0xFF
            if 0x60 <= r <= 0x74 and not self.regs[0xA9] & 0x10:
                out.append(0)  # the low bank is only reachable with CFG0.REG_BANK set
                continue
            out.append(self.regs[r])
            if r == 0x94:
                self._latched = True
        return out

    def write(self, register: int, data: list[int]) -> None:
        if register <= 0x13 and len(data) > 1:
            self.smux_block_writes += 1
        for i, v in enumerate(data):
            r = (register + i) & 0xFF
            if r <= 0x13:
                self.smux_ram[r] = v
            elif 0x60 <= r <= 0x74:
                if self.regs[0xA9] & 0x10:
                    self.regs[r] = v
            elif r == 0x80:
                self._enable(v)
            elif r in (0x92, 0x94) or 0x95 <= r <= 0xA0 or r == 0xA3:
                continue  # read-only
            else:
                self.regs[r] = v

    def _enable(self, v: int) -> None:
        if not v & 0x01:
            self.regs[0x80] = 0
            self._sp_t = None
            return
        if v & 0x10:  # SMUXEN: execute the SMUX command, then the bit clears itself
            if (self.regs[0xAF] >> 3) & 0b11 == 2:
                self._apply_smux()
            v &= ~0x10
        if v & 0x02 and not self.regs[0x80] & 0x02:  # SP_EN rising: a new integration starts
            self._sp_t = self.clock.now()
            self.regs[0xA3] &= ~0x58  # AVALID and both saturation bits: this integration's own
            self.regs[0x94] = 0
        elif not v & 0x02:
            self._sp_t = None
        self.regs[0x80] = v
