"""The pipette's [pipette] section of the bench config: the relay board, its wiring and the pipette's volumes."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, field_validator, model_validator

from ...shared.config import Section
from ...shared.model import Model


class CalibrationPoint(Model):
    nominal_ul: float = Field(gt=0)
    factor: float = Field(gt=0.5, lt=1.5)  # actuation time multiplier at this volume


class PipetteConfig(Section):
    SECTION: ClassVar[str] = "pipette"

    # The published bench's SainSmart 8-channel board is an FTDI FT245R; LCUS (CH340) boards also work.
    driver: Literal["lcus", "ft245r"] = "ft245r"
    port: str = "/dev/ttyUSB0"
    ftdi_url: str = "ftdi:///1"
    # FT245R: the USB bus pyftdi looks on. None: this machine's (libusb); "udp://127.0.0.1:<port>": the
    # simulated bench's FT245R board, each USB transfer a datagram (usb_link.py).
    usb_bus: str | None = Field(None, pattern=r"^udp://[\w.-]+:\d{1,5}$")
    # Each actuator is on two relays (extend, retract), wired for polarity reversal.
    channels: dict[str, int] = Field(
        default_factory=lambda: {
            "plunger": 1, "plunger_up": 2, "eject": 3, "eject_up": 4, "stirrer": 5, "drain": 6, "rinse": 7
        }
    )
    bit_map: dict[int, int] = Field(default_factory=dict)  # FT245R: channel -> bit (default n-1)
    board_channels: int = Field(8, ge=1, le=8)
    frame_gap_s: float | None = Field(None, ge=0, le=1)  # LCUS: time between frames (default: the board's 10 ms)
    status_query: bool = True  # LCUS: the board answers the 0xFF status query (checked at open, read after all-off)
    # LCUS: its status answer is trusted this long after the last frame, and only when two in a row agree.
    status_settle_s: float | None = Field(None, ge=0, le=2)  # default: the driver's 100 ms
    min_ul: float = Field(100.0, gt=0)
    max_ul: float = Field(1000.0, gt=0)
    stroke_mm: float = Field(30.0, gt=0)
    speed_mm_s: float = Field(15.0, gt=0)
    eject_stroke_mm: float = Field(50.0, gt=0)
    calibration: list[CalibrationPoint] = Field(default_factory=list)
    # A press the pipette measured off by more than this (a descheduled process, a late relay frame) is
    # released and pressed again before the tip enters the liquid; press_attempts in all, then an error.
    press_tolerance_pct: float = Field(5.0, gt=0, le=50)
    press_attempts: int = Field(3, ge=1, le=10)
    # The pulse timer's thread at this SCHED_FIFO priority where permitted (0: normal priority; pulse.py).
    realtime_priority: int = Field(50, ge=0, le=99)
    pump_ul_s: float = Field(4000.0, gt=0)  # drain and rinse pumps on the mixing vessel (spare channels)

    @field_validator("channels")
    @classmethod
    def _channels(cls, v: dict[str, int]) -> dict[str, int]:
        for role in ("plunger", "plunger_up", "eject", "eject_up"):
            if role not in v:
                raise ValueError(f"must map '{role}' to a relay channel")
        for role, ch in v.items():
            if not 1 <= ch <= 16:
                raise ValueError(f"channel of {role!r} must be 1..16, got {ch}")
        if len(set(v.values())) != len(v):
            raise ValueError("two roles share one relay channel")
        return v

    @model_validator(mode="after")
    def _range(self) -> PipetteConfig:
        if self.min_ul >= self.max_ul:
            raise ValueError("min_ul must be below max_ul")
        for ch, bit in self.bit_map.items():
            if not 1 <= ch <= self.board_channels or not 0 <= bit <= 7:
                raise ValueError(f"bit_map: channel {ch} -> bit {bit}: channels are 1..{self.board_channels}, "
                                 "bits 0..7")
        if len(set(self.ft245r_bits().values())) != self.board_channels:
            raise ValueError("bit_map: two channels drive one bit")
        return self

    def ft245r_bits(self) -> dict[int, int]:
        """Channel -> FT245R data bit: channel n on bit n-1 unless the bit map says otherwise."""
        return {ch: self.bit_map.get(ch, ch - 1) for ch in range(1, self.board_channels + 1)}

    @property
    def full_stroke_s(self) -> float:
        return self.stroke_mm / self.speed_mm_s
