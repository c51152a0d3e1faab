"""The gantry's [gantry] section of the bench config: which printer interface, and how it may move."""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar, Literal

from pydantic import Field, model_validator

from ...shared.config import Limits, Section

if TYPE_CHECKING:
    from ...shared.config import BenchConfig
    from ...shared.deck import Deck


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
    # Liquid on the bed (the Neptune 4's bed moves in Y) and in the tip: every command's motion runs under
    # Klipper's SET_VELOCITY_LIMIT with these (mm/s^2, mm/s, and optionally its square_corner_velocity),
    # undone to the printer's own [printer] values after. At the stock 3000 mm/s^2 and 150 mm/s a 50 mL
    # tube filled to 1.4 mm below its rim sloshes over (docs/devices.md). False: the printer's own limits.
    # What moves the bed: the Neptune 4's bed moves in Y under a carriage that moves in X and Z (its liquid
    # sloshes on Y moves; the twin draws the deck moving); "none": a printer whose bed stays still (CoreXY).
    bed_axis: Literal["y", "none"] = "y"
    liquid_limits: bool = True
    liquid_accel: float = Field(1500.0, gt=0)
    liquid_speed: float = Field(100.0, gt=0)
    liquid_corner_velocity: float | None = Field(None, ge=0)

    @model_validator(mode="after")
    def _liquid_within_the_printer(self) -> GantryConfig:
        for name, value, lim, what in (("liquid_accel", self.liquid_accel, self.limits.max_accel, "max_accel"),
                                       ("liquid_speed", self.liquid_speed, self.limits.max_velocity, "max_velocity")):
            if value > lim:
                raise ValueError(f"{name}: {value:g} is above gantry.limits.{what} ({lim:g}): a liquid limit "
                                 "may only slow the printer down")
        return self

    def motion(self) -> tuple[float, float]:
        """(max velocity, max accel) the gantry plans with: the printer's, capped by the liquid limits."""
        lim = self.limits
        if not self.liquid_limits:
            return lim.max_velocity, lim.max_accel
        return min(lim.max_velocity, self.liquid_speed), min(lim.max_accel, self.liquid_accel)

    def liquid_command(self) -> str | None:
        """The SET_VELOCITY_LIMIT that holds the liquid limits; None without them."""
        if not self.liquid_limits:
            return None
        words = [f"{k}={v:g}" for k, v in (("VELOCITY", self.liquid_speed), ("ACCEL", self.liquid_accel),
                                            ("SQUARE_CORNER_VELOCITY", self.liquid_corner_velocity)) if v is not None]
        return "SET_VELOCITY_LIMIT " + " ".join(words)


def bench_deck(config: BenchConfig, *, state: bool = True, owner: bool = False) -> Deck:
    """This bench's deck: its file, every labware checked against the gantry's travel; with `state`, as it is now
    (tips used, contents) in the bench's deck-state file: kept so by its `owner` (the run service alone), a view
    that refuses changes for everyone else."""
    from ...shared.deck import load_deck

    return load_deck(config.path(config.deck), GantryConfig.of(config).limits,
                     config.path(config.deck_state) if state else None, owner=owner)
