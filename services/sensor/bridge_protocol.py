"""The AS7341 serial bridge's line protocol (a microcontroller between the chip and USB serial).

Host to bridge, one command per line:  MEASURE | STREAM 0|1 | SET ATIME n | SET ASTEP n | SET GAIN n | LED 0|1
Bridge to host:  OK | ERR <message> | a reading:

    AS7341,<seq>,<atime>,<astep>,<gain>,<f1>,<f2>,<f3>,<f4>,<f5>,<f6>,<f7>,<f8>,<clear>,<nir>*<XX>

where XX is the XOR of every byte between the leading 'A' and '*' as two hex digits (as NMEA).
Counts are raw ADC counts; integration time = (ATIME+1)(ASTEP+1) x 2.78 us; gain index 0..10 = 0.5x..512x.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import reduce

from .reading import Reading

CHANNELS = ["f1", "f2", "f3", "f4", "f5", "f6", "f7", "f8", "clear", "nir"]
WAVELENGTHS = [415, 445, 480, 515, 555, 590, 630, 680]
GAINS = [0.5, 1, 2, 4, 8, 16, 32, 64, 128, 256, 512]


class FrameError(ValueError):
    pass


@dataclass(frozen=True)
class BridgeReading:
    seq: int
    atime: int
    astep: int
    gain_index: int
    counts: tuple[int, ...]  # f1..f8, clear, nir

    @property
    def integration_ms(self) -> float:
        return (self.atime + 1) * (self.astep + 1) * 2.78e-3

    @property
    def gain(self) -> float:
        return GAINS[self.gain_index]

    @property
    def full_scale(self) -> int:
        return min(65535, (self.atime + 1) * (self.astep + 1))

    def reading(self) -> Reading:
        return Reading("as7341", self.seq, tuple(CHANNELS), tuple(WAVELENGTHS), self.counts, self.integration_ms,
                       self.gain, self.full_scale)


def checksum(body: str) -> str:
    return f"{reduce(lambda a, c: a ^ ord(c), body, 0):02X}"


def format_reading(r: BridgeReading) -> str:
    body = ",".join(["AS7341", str(r.seq), str(r.atime), str(r.astep), str(r.gain_index), *map(str, r.counts)])
    return f"{body}*{checksum(body)}"


def parse_reading(line: str) -> BridgeReading:
    """One line to a reading; FrameError names what is wrong (never anything else)."""
    line = line.strip()
    if not line.startswith("AS7341,"):
        raise FrameError(f"not a reading line: {line[:40]!r}")
    body, star, cs = line.rpartition("*")
    if not star or len(cs) != 2:
        raise FrameError("missing *XX checksum (truncated line?)")
    if checksum(body).upper() != cs.upper():
        raise FrameError(f"checksum mismatch: line says {cs}, bytes give {checksum(body)}")
    parts = body.split(",")
    if len(parts) != 5 + len(CHANNELS):
        raise FrameError(f"expected {5 + len(CHANNELS)} fields, got {len(parts)}")
    try:
        nums = [int(p) for p in parts[1:]]
    except ValueError as exc:
        raise FrameError(f"non-integer field: {exc}") from exc
    seq, atime, astep, gain, *counts = nums
    if not (0 <= atime <= 255 and 0 <= astep <= 65534 and 0 <= gain < len(GAINS)):
        raise FrameError("settings out of range")
    if any(not 0 <= c <= 65535 for c in counts):
        raise FrameError("count out of range 0..65535")
    return BridgeReading(seq, atime, astep, gain, tuple(counts))
