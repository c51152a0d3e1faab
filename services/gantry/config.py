"""The gantry's [gantry] section of the bench config: which printer interface, and how it may move."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field

from ...shared.config import Limits, Section


class GantryConfig(Section):
    SECTION: ClassVar[str] = "gantry"

    driver: Literal["klipper", "moonraker"] = "klipper"
    port: str = "/tmp/printer"
    baudrate: int = 250000
    url: str = "http://127.0.0.1:7125"
    api_key: str | None = None
    limits: Limits = Limits()
    travel_speed: float = Field(150.0, gt=0)  # mm/s for X/Y travel
    z_speed: float = Field(15.0, gt=0)  # mm/s for Z
    min_speed: float = Field(0.1, gt=0)  # mm/s: slower moves are refused (a typo, not a plan)
    # Bounded look-ahead: never more than this many seconds of motion queued in the printer, so a
    # gantry service that dies leaves the carriage stopping within it (long moves go out in pieces).
    lookahead_s: float = Field(1.0, gt=0.05, le=10)
    max_move_s: float = Field(600.0, gt=0)  # a move planned to take longer is refused
    home_timeout_s: float = Field(180.0, gt=0)  # G28 of all three axes at their homing speeds
    restart_timeout_s: float = Field(60.0, gt=0)  # FIRMWARE_RESTART until Ready
    timeout_margin_s: float = Field(5.0, gt=0)  # wall seconds added to every planned wait
