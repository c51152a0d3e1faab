"""The sensor vessel's pumps (spare relay channels): drain to waste, rinse water in, stir.

Lab-level procedures shared by campaigns and protocol runs; each keeps the tracked deck in step with
what the pumps do (the drain leaves a residual it cannot reach).
"""

from __future__ import annotations

from typing import Any

from ..services.pipette.config import PipetteConfig
from ..services.pipette.relay import MIN_ON_S
from ..shared.deck import Well
from ..shared.errors import Refused

DRAIN_S = 2.0  # drain pump on-time: empties the vessel to its residual
DRAIN_RESIDUAL_UL = 10.0  # what the drain cannot reach
RINSE_STIR_S = 2.0


def pumped_vessel(deck: Any, name: str) -> Well:
    """The named vessel, if it is the one with the pumps (the deck's sensor vessel)."""
    well = deck.well(name)
    if deck.sensor_vessel() is not well:
        raise Refused(f"{well.ref} has no drain or rinse pump (only the sensor vessel does)", code="no_pump")
    return well


def book_drain(well: Well) -> None:
    """The tracked deck after a drain: the residual keeps the mixture's proportions."""
    if well.volume_ul > DRAIN_RESIDUAL_UL:
        well.take(well.volume_ul - DRAIN_RESIDUAL_UL)


def check_pumpable(volume_ul: float, pump_ul_s: float) -> None:
    """A fill must run the pump long enough for the relay board to time it."""
    if volume_ul / pump_ul_s < MIN_ON_S:
        raise Refused(f"a fill of {volume_ul:g} uL runs the pump {volume_ul / pump_ul_s * 1000:.0f} ms; "
                      f"the shortest it can time is {MIN_ON_S * 1000:.0f} ms ({MIN_ON_S * pump_ul_s:g} uL)",
                      code="too_small")


def check_fill(well: Well, volume_ul: float) -> None:
    if well.volume_ul + volume_ul > well.capacity_ul + 1e-6:
        raise Refused(f"{well.ref} would overflow: {well.volume_ul:.0f} + {volume_ul:g} > {well.capacity_ul:g} uL",
                      code="overflow")


def book_fill(well: Well, volume_ul: float) -> None:
    check_fill(well, volume_ul)
    well.add({"water": volume_ul})


def drain(lab: Any, vessel: str) -> None:
    well = pumped_vessel(lab.deck, vessel)
    lab.pipette.switch("drain", "seconds", DRAIN_S)
    book_drain(well)


def fill(lab: Any, vessel: str, volume_ul: float) -> None:
    """Pump water in, then stir it through."""
    well = pumped_vessel(lab.deck, vessel)
    rate = PipetteConfig.of(lab.config).pump_ul_s
    check_pumpable(volume_ul, rate)
    check_fill(well, volume_ul)
    ran = lab.pipette.switch("rinse", "seconds", volume_ul / rate)["last_actuation"]["actual_s"]
    book_fill(well, min(well.capacity_ul - well.volume_ul, ran * rate))  # what the pump ran, not what was asked
    lab.pipette.stir("seconds", RINSE_STIR_S)


def rinse(lab: Any, vessel: str, volume_ul: float) -> None:
    """Drain, and with water: fill, stir, drain again."""
    drain(lab, vessel)
    if volume_ul > 0:
        fill(lab, vessel, volume_ul)
        drain(lab, vessel)
