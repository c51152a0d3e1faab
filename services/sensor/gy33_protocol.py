"""The GY-33 colour module's UART protocol (a TCS34725 behind an STM32), as in devices.md section 4.

Module to host: `5A 5A <type> <len> <data...> <sum>`, sum = (every previous byte) & 0xFF.
Host to module: `A5 <cmd> <(0xA5 + cmd) & 0xFF>`.
"""

from __future__ import annotations

from dataclasses import dataclass

HEADER = b"\x5a\x5a"
RAW, LUX, RGB, ADDRESS = 0x15, 0x25, 0x45, 0x55
LENGTHS = {RAW: 8, LUX: 6, RGB: 3, ADDRESS: 1}

CONTINUOUS_RGB, CONTINUOUS_RAW = 0x81, 0x84
QUERY_RAW, QUERY_LUX, QUERY_RGB = 0x51, 0x52, 0x54
BAUD_9600, BAUD_115200 = 0xAE, 0xAF
WHITE_BALANCE = 0xBB
LED_BASE = 0x60  # + n, n = 0 (brightest) .. 10 (off)
INTEGRATION = {700.0: 0x58, 154.0: 0x59, 100.0: 0x5A, 24.0: 0x5B, 2.4: 0x5C}  # ms -> command
INTEGRATION_MS = {v: k for k, v in INTEGRATION.items()}
WAVELENGTHS = (615, 525, 465)  # the TCS34725's R, G, B filter peaks, nm
CHANNELS = ("r", "g", "b", "clear")


def command(cmd: int) -> bytes:
    if not 0 <= cmd <= 0xFF:
        raise ValueError(f"command byte must be 0..255, got {cmd}")
    return bytes([0xA5, cmd, (0xA5 + cmd) & 0xFF])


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
