"""The GY-33 colour module's UART protocol (a TCS34725 behind an STM32), as in devices.md section 4.

Module to host: `5A 5A <type> <len> <data...> <sum>`, sum = (every previous byte) & 0xFF.
Host to module: `<header> <cmd> <(header + cmd) & 0xFF>`, header 0xA5, or 0xAA for the I2C address
commands. Continuous output is one command, `0x80 | bits` (bit 2 raw, bit 1 lux/CT/colour, bit 0
processed RGB): `A5 84` streams raw frames and `A5 80` stops them; the module keeps that setting
across power cycles, and it needs about 100 ms after each configuration command before the next.
A query (`A5 51`...) sends one frame and leaves continuous output as it was. Sources, and what is
unverified on a real module: docs/devices.md.
"""

from __future__ import annotations

from dataclasses import dataclass

HEADER = b"\x5a\x5a"
RAW, LUX, RGB, ADDRESS = 0x15, 0x25, 0x45, 0x55
LENGTHS = {RAW: 8, LUX: 6, RGB: 3, ADDRESS: 1}

OUTPUT = 0x80  # | OUT_RAW / OUT_LUX / OUT_RGB; 0x80 alone stops continuous output
OUT_RGB, OUT_LUX, OUT_RAW = 0x01, 0x02, 0x04
CONTINUOUS_RGB, CONTINUOUS_RAW, STOP = OUTPUT | OUT_RGB, OUTPUT | OUT_RAW, OUTPUT
QUERY_RAW, QUERY_LUX, QUERY_RGB = 0x51, 0x52, 0x54
SAVE_LED = 0xCC
ADDRESS_HEADER, QUERY_ADDRESS = 0xAA, 0xF5  # AA F5 asks for the I2C address; AA <0..0x7F> sets it
CONFIG_GAP_S = 0.1  # the module's settling time after a configuration command
# The 0x25 frame's colour field is a bit field (QuirkyCort/micropython-gy33's protocol notes).
COLOUR_BITS = {0: "red", 1: "yellow", 2: "pink", 3: "white", 4: "black", 5: "green", 6: "navy", 7: "blue"}
BAUD_9600, BAUD_115200 = 0xAE, 0xAF
WHITE_BALANCE = 0xBB
LED_BASE = 0x60  # + n, n = 0 (brightest) .. 10 (off)
INTEGRATION = {700.0: 0x58, 154.0: 0x59, 100.0: 0x5A, 24.0: 0x5B, 2.4: 0x5C}  # ms -> command
INTEGRATION_MS = {v: k for k, v in INTEGRATION.items()}
WAVELENGTHS = (615, 525, 465)  # the TCS34725's R, G, B filter peaks, nm
CHANNELS = ("r", "g", "b", "clear")


def command(cmd: int, header: int = 0xA5) -> bytes:
    if not 0 <= cmd <= 0xFF:
        raise ValueError(f"command byte must be 0..255, got {cmd}")
    if header not in (0xA5, ADDRESS_HEADER):
        raise ValueError(f"command header must be 0xA5 or 0xAA, got 0x{header:02X}")
    return bytes([header, cmd, (header + cmd) & 0xFF])


def set_address(address: int) -> bytes:
    """AA <address> <sum>: the module's 7-bit I2C address (used in its I2C mode)."""
    if not 0 <= address <= 0x7F:
        raise ValueError(f"I2C address must be 0..0x7F, got 0x{address:02X}")
    return command(address, ADDRESS_HEADER)


def colours(field: int) -> list[str]:
    """The colour classes a 0x25 frame's colour field names (a bit field; more than one may be set)."""
    return [name for bit, name in COLOUR_BITS.items() if field >> bit & 1]


def led(level: int) -> bytes:
    if not 0 <= level <= 10:
        raise ValueError(f"LED level must be 0 (brightest) .. 10 (off), got {level}")
    return command(LED_BASE + level)


def frame(kind: int, data: bytes) -> bytes:
    body = HEADER + bytes([kind, len(data)]) + data
    return body + bytes([sum(body) & 0xFF])


def full_scale(integration_ms: float) -> int:
    """The TCS34725's maximum count: min(65535, 1024 x cycles of 2.4 ms)."""
    return min(65535, 1024 * max(1, round(integration_ms / 2.4)))


def saturates_at(integration_ms: float) -> int:
    """Where a TCS34725 count stops meaning light: below 150 ms of integration, ripple saturation sets in at
    75 % of full scale (ams DN40, "Lux and CCT calculations", saturation); otherwise at full scale."""
    fs = full_scale(integration_ms)
    return int(0.75 * fs) if integration_ms < 150 else fs


@dataclass(frozen=True)
class Frame:
    kind: int
    data: bytes

    def values(self) -> tuple[int, ...]:
        """Raw: R, G, B, C; lux: lux, colour temperature K, colour class (u16 big-endian each); RGB: 3 bytes."""
        if self.kind in (RAW, LUX):
            return tuple(int.from_bytes(self.data[i:i + 2], "big") for i in range(0, len(self.data), 2))
        return tuple(self.data)


class FrameParser:
    """Bytes in, whole frames out; resynchronises on the next header after garbage or a bad frame."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.bad_frames = 0
        self.skipped_bytes = 0
        self.last_error: str | None = None

    def feed(self, data: bytes) -> list[Frame]:
        self.buf += data
        out: list[Frame] = []
        while True:
            start = self.buf.find(HEADER)
            if start < 0:
                keep = 1 if self.buf.endswith(HEADER[:1]) else 0  # a header may be split across reads
                self.skipped_bytes += len(self.buf) - keep
                del self.buf[: len(self.buf) - keep]
                return out
            if start:
                self.skipped_bytes += start
                del self.buf[:start]
            if len(self.buf) < 4:
                return out
            kind, n = self.buf[2], self.buf[3]
            if LENGTHS.get(kind) != n:
                self._bad(f"frame type 0x{kind:02X} with length {n} (known: "
                          + ", ".join(f"0x{k:02X}/{v}" for k, v in LENGTHS.items()) + ")")
                continue
            if len(self.buf) < 5 + n:
                return out  # partial: wait for the rest
            body, chk = bytes(self.buf[: 4 + n]), self.buf[4 + n]
            if sum(body) & 0xFF != chk:
                self._bad(f"checksum 0x{chk:02X} != 0x{sum(body) & 0xFF:02X} on a 0x{kind:02X} frame")
                continue
            del self.buf[: 5 + n]
            out.append(Frame(kind, body[4:]))

    def _bad(self, why: str) -> None:
        self.bad_frames += 1
        self.last_error = why
        del self.buf[:1]  # drop this header's first byte; the scan finds the next one
