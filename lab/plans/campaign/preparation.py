"""A campaign's bench work on one cell: the references, then each formulation prepared and measured, in
the stirred sensor vessel (rinsed between experiments) or a fresh well of a plate read by the carriage
sensor. One campaign on one bench and each cell of a fleet campaign prepare alike through it.
"""

from __future__ import annotations

from typing import Any, Protocol

from ....shared.deck import Well
from ....shared.errors import BadInput, Refused
from ... import vessel
from ...senses import check_reading
from ...transfer import check_source

BLANK_UL = 1300.0  # water for the blank: the largest formulation's volume


class Sleeper(Protocol):
    def sleep(self, seconds: float) -> None:
        """Bench time that an abort ends (the engine's)."""


class Preparation:
    def __init__(self, lab: Any, spec: Any) -> None:  # spec: a CampaignSpec
        self.lab, self.spec = lab, spec
        self.engine: Sleeper | None = None  # bound by the plan
        self.used_wells: set[str] = set()
        self.wavelengths: list[float] = []  # the sensor's channels, once it has measured
        if spec.prepare == "wells":
            deck = lab.deck
            if deck.spec.carriage_sensor is None:
                raise BadInput("prepare: 'wells' needs a carriage-mounted sensor to read each well (the deck has "
                               "no carriage_sensor)", field="prepare")
            deck.well(spec.plate)  # names the plate or raises

    def _next_well(self) -> Well:
        for w in self.lab.deck.wells[self.spec.plate].values():
            if not w.contents and w.ref not in self.used_wells:
                self.used_wells.add(w.ref)
                return w
        raise Refused(f"{self.spec.plate} has no empty well left for the next formulation", code="plate_full")

    def _sensor_over(self, well: Well) -> None:
        deck = self.lab.deck
        cs = deck.spec.carriage_sensor
        self.lab.gantry.move_to(well.x - cs.dx, well.y - cs.dy, deck.safe_z)

    def _where(self) -> str:
        """The vessel to prepare the next formulation in (rinsed, or a fresh well)."""
        if self.spec.prepare == "wells":
            return self._next_well().ref
        vessel.rinse(self.lab, self.spec.vessel, self.spec.rinse_ul)
        return self.spec.vessel

    def _measure(self, where: str) -> list[float]:
        if self.spec.prepare == "wells":
            assert self.engine is not None
            self.engine.bench_sleep(self.spec.settle_s)  # no stirrer under the plate: let it even out (abortable)
            self._sensor_over(self.lab.deck.well(where))
        else:
            self.lab.pipette.stir("seconds", self.spec.stir_s)
        res = self.lab.sensor.measure(n=self.spec.readings, sensor=self.spec.sensor)
        self.wavelengths = list(res["wavelengths"])  # the sensor's channels (8 for the AS7341, 3 for RGB)
        # A reading that did not see the dye the deck says went in is a fault, never a trial's value.
        check_reading(self.lab.deck, self.lab.deck.well(where), res["normalised"], res.get("normalised_sd", ()))
        return res["normalised"]

    def check(self, candidate: tuple[int, ...]) -> None:
        """Before anything moves: a formulation of the campaign's liquids, their sources holding enough, a tip for
        each, room where it is made (Refused or BadInput naming what is short)."""
        if len(candidate) != len(self.spec.liquids) or min(candidate) < 0:
            raise BadInput(f"candidate: {len(self.spec.liquids)} non-negative unit counts, one per liquid "
                           f"({', '.join(self.spec.liquids)})", field="candidate")
        deck = self.lab.deck
        parts = [(liquid, units * self.spec.unit_ul) for liquid, units in zip(self.spec.liquids, candidate,
                                                                               strict=True) if units > 0]
        if deck.tips_left() < len(parts):
            raise Refused(f"{deck.tips_left()} tips left for {len(parts)} transfers: refill the racks (rainbot-svc "
                          "deck refill-tips)", code="out_of_tips")
        for liquid, ul in parts:
            check_source(deck.well(liquid), ul)
        total = sum(ul for _, ul in parts)
        if self.spec.prepare == "wells":
            free = [w for w in deck.wells[self.spec.plate].values() if not w.contents and w.ref not in self.used_wells]
            if not free:
                raise Refused(f"{self.spec.plate} has no empty well left for the next formulation", code="plate_full")
            if total > free[0].capacity_ul + 1e-6:
                raise Refused(f"{total:g} uL would overflow {free[0].ref} ({free[0].capacity_ul:g} uL)",
                              code="overflow")
        else:
            well = deck.well(self.spec.vessel)
            if total > well.capacity_ul + 1e-6:
                raise Refused(f"{total:g} uL would overflow {well.ref} ({well.capacity_ul:g} uL)", code="overflow")

    def prepare_and_measure(self, candidate: tuple[int, ...]) -> tuple[list[float], str]:
        """The formulation made (fresh tips, tracked) and its blank-normalised spectrum; and where it is."""
        where = self._where()
        for liquid, units in zip(self.spec.liquids, candidate, strict=True):
            if units > 0:
                self.lab.transfer(liquid, where, units * self.spec.unit_ul)
        return self._measure(where), where

    def references(self) -> str:
        """Dark and blank (clear water where formulations are made); returns where the blank was."""
        if self.spec.prepare == "wells":
            where = self._next_well().ref
            self.lab.transfer("water", where, BLANK_UL)
            self._sensor_over(self.lab.deck.well(where))
        else:
            where = self.spec.vessel
            vessel.drain(self.lab, where)
            vessel.fill(self.lab, where, BLANK_UL)
        self.lab.sensor.dark(n=self.spec.readings, sensor=self.spec.sensor)
        blank = self.lab.sensor.blank(n=self.spec.readings, sensor=self.spec.sensor)
        self.wavelengths = list(blank["wavelengths"])
        return where
