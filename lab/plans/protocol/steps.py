"""Protocol steps. Each kind is one class: its fields are the protocol file's schema, and it books its
effect on the tracked deck (the dry run, and the replay on resume), estimates its bench time, and runs
itself on the bench. A new kind is one class here, listed in STEP_TYPES; nothing else dispatches on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import Field

from ....services.gantry.config import GantryConfig
from ....services.pipette.config import PipetteConfig
from ....services.sensor import ryb
from ....shared.config import BenchConfig
from ....shared.deck import Deck, Well
from ....shared.errors import RainbotError, Refused
from ....shared.model import Model
from ....shared.vocab import DyeName, SensorName
from ...senses import check_reading, dye_fraction
from ...transfer import SETTLE_S, book_part, check_transfer
from ...vessel import DRAIN_S, RINSE_STIR_S, book_drain, book_fill, check_pumpable, fill, pumped_vessel, rinse

BLANK_DYE_TRACE = 0.001  # a rinse leaves traces; a thousandth of the volume is optically nothing
READING_S = 0.3  # one sensor reading, for estimates


@dataclass
class Books:
    """What booking and estimating a step needs: the tracked deck, the bench config, the sensed vessel."""

    deck: Deck
    cfg: BenchConfig
    vessel: str


@dataclass
class StepRun:
    """A step running: the lab client, the engine (log, operator waits, abortable sleeps),
    the step's key in the run log, and what an interrupted transfer still has to move."""

    lab: Any
    engine: Any
    cfg: BenchConfig
    vessel: str
    key: str
    remaining_ul: float | None = None
    # The run's last reading of each vessel and its dye fraction then (lab/senses.py compares the next with it).
    seen: dict[str, tuple[list[float], float]] | None = None


XY = tuple[float, float]


class Step(Model):
    kind: str

    def book(self, b: Books) -> str:
        """Apply the completed step to the tracked deck (or raise naming the problem); says what it did."""
        raise NotImplementedError

    def estimate(self, b: Books, position: XY) -> tuple[float, XY]:
        """Seconds on the bench, and where the carriage ends (motion at the configured speeds)."""
        return 0.0, position

    def run(self, b: StepRun) -> dict[str, Any] | None:
        """Do the step on the bench; what it did, where a caller wants it (a transfer: what it moved)."""
        raise NotImplementedError


class Transfer(Step):
    kind: Literal["transfer"]
    source: str
    destination: str
    volume_ul: float = Field(gt=0)

    def book(self, b: Books) -> str:
        pc = PipetteConfig.of(b.cfg)
        src, dst, parts = check_transfer(b.deck, self.source, self.destination, self.volume_ul, pc.min_ul, pc.max_ul)
        b.deck.use_tip(b.deck.next_tip())
        for v in parts:
            book_part(src, dst, v)
        return f"{self.volume_ul:g} uL {src.ref} -> {dst.ref}" + (f" ({len(parts)} aspirations)" if len(parts) > 1
                                                                   else "")

    def estimate(self, b: Books, position: XY) -> tuple[float, XY]:
        pc, gc, deck = PipetteConfig.of(b.cfg), GantryConfig.of(b.cfg), b.deck
        try:
            src, dst = deck.well(self.source), deck.well(self.destination)
            tip, waste = deck.next_tip(), deck.waste()
        except RainbotError:
            return 0.0, position
        n = max(1, math.ceil(self.volume_ul / pc.max_ul))
        hops = [(tip.x, tip.y)] + [(src.x, src.y), (dst.x, dst.y)] * n + [(waste.x, waste.y)]
        xy, here = 0.0, position
        for h in hops:
            xy += math.dist(here, h)
            here = h
        dz = deck.safe_z - min(w.z_bottom for w in (tip, src, dst))
        z_s = (2 + 4 * n + 2) * dz / gc.z_speed
        stroke = pc.full_stroke_s
        act = n * (self.volume_ul / n / pc.max_ul * stroke + 3 * (stroke + 0.1) + SETTLE_S) + 2 * pc.eject_stroke_mm / \
            pc.speed_mm_s
        return xy / gc.travel_speed + z_s + act, here

    def run(self, b: StepRun) -> dict[str, Any] | None:
        volume = self.volume_ul if b.remaining_ul is None else b.remaining_ul
        if volume <= 1e-6:
            return None
        return b.lab.transfer(self.source, self.destination, volume,
                              on_stage=lambda stage, **d: b.engine.record({"kind": "stage", "unit": b.key,
                                                                           "stage": stage, **d}))


class Mix(Step):
    """Stir the sensor vessel for `seconds`."""

    kind: Literal["mix"]
    seconds: float = Field(gt=0, le=3600)

    def book(self, b: Books) -> str:
        b.deck.well(b.vessel)
        return f"stir {self.seconds:g} s"

    def estimate(self, b: Books, position: XY) -> tuple[float, XY]:
        return self.seconds, position

    def run(self, b: StepRun) -> None:
        b.lab.pipette.stir("seconds", self.seconds)


class Measure(Step):
    kind: Literal["measure"]
    name: str = Field(min_length=1, description="the result's name in the run log and summary")
    n: int = Field(5, ge=1, le=100)
    sensor: SensorName | None = None
    ryb: bool = Field(False, description="compare measured with expected R/Y/B % of the vessel's dyes")

    def book(self, b: Books) -> str:
        well = b.deck.well(b.vessel)
        if well.volume_ul <= 0:
            raise Refused(f"measure: {well.ref} is empty", code="empty")
        return f"measure {self.name!r}" + (" (RYB)" if self.ryb else "")

    def estimate(self, b: Books, position: XY) -> tuple[float, XY]:
        return self.n * READING_S, position

    def run(self, b: StepRun) -> None:
        res = b.lab.sensor.measure(n=self.n, sensor=self.sensor)
        deck, well = b.lab.deck, b.lab.deck.well(b.vessel)
        check_reading(deck, well, res["normalised"], res.get("normalised_sd", ()),
                      (b.seen or {}).get(b.vessel))  # the deck and the senses agree, or the run waits
        if b.seen is not None:
            b.seen[b.vessel] = (list(res["normalised"]), dye_fraction(deck, well))
        data = {k: res[k] for k in ("wavelengths", "normalised", "normalised_sd", "counts") if k in res}
        rec: dict[str, Any] = {"kind": "result", "unit": b.key, "name": self.name, "data": data}
        line = f"  {self.name}: " + " ".join(f"{v:.3f}" for v in res["normalised"])
        if self.ryb:
            if "ryb" not in res:
                raise Refused("measure: no RYB from the sensor: run reference_dye for red, yellow and blue first",
                              code="no_dye_reference")
            expected = ryb.expected(dye_volumes(deck, well))
            err = ryb.error_pp(res["ryb"], expected)
            rec["ryb"] = {"name": self.name, "measured": res["ryb"], "expected": expected, "error_pp": err}
            m, e = res["ryb"], expected
            line = (f"  {self.name}: measured R {m['red']:5.1f} Y {m['yellow']:5.1f} B {m['blue']:5.1f} %   "
                    f"expected R {e['red']:5.1f} Y {e['yellow']:5.1f} B {e['blue']:5.1f} %   "
                    f"error {max(abs(v) for v in err.values()):.2f} pp")
        b.engine.record(rec)
        b.engine.say(line)


class Wait(Step):
    kind: Literal["wait"]
    seconds: float = Field(gt=0, le=86400)

    def book(self, b: Books) -> str:
        return f"wait {self.seconds:g} s"

    def estimate(self, b: Books, position: XY) -> tuple[float, XY]:
        return self.seconds, position

    def run(self, b: StepRun) -> None:
        b.engine.bench_sleep(self.seconds)


class Pause(Step):
    """Wait for the operator (`rainbot-svc run-ctl resume`), showing the message."""

    kind: Literal["pause"]
    message: str = Field(min_length=1)

    def book(self, b: Books) -> str:
        return f"pause: {self.message}"

    def run(self, b: StepRun) -> None:
        b.engine.pause_here(self.message)


class Empty(Step):
    """Drain the sensor vessel (to its residual); with rinse_ul, rinse with water and drain again."""

    kind: Literal["empty"]
    rinse_ul: float = Field(0.0, ge=0)

    def book(self, b: Books) -> str:
        well = pumped_vessel(b.deck, b.vessel)
        book_drain(well)
        if self.rinse_ul > 0:
            check_pumpable(self.rinse_ul, PipetteConfig.of(b.cfg).pump_ul_s)
            book_fill(well, self.rinse_ul)
            book_drain(well)
        return f"drain {well.ref}" + (f", rinse {self.rinse_ul:g} uL" if self.rinse_ul else "")

    def estimate(self, b: Books, position: XY) -> tuple[float, XY]:
        pump = PipetteConfig.of(b.cfg).pump_ul_s
        return DRAIN_S + (self.rinse_ul / pump + RINSE_STIR_S + DRAIN_S if self.rinse_ul else 0.0), position

    def run(self, b: StepRun) -> None:
        rinse(b.lab, b.vessel, self.rinse_ul)


class Fill(Step):
    """Pump water into the sensor vessel."""

    kind: Literal["fill"]
    volume_ul: float = Field(gt=0)

    def book(self, b: Books) -> str:
        well = pumped_vessel(b.deck, b.vessel)
        check_pumpable(self.volume_ul, PipetteConfig.of(b.cfg).pump_ul_s)
        book_fill(well, self.volume_ul)
        return f"{self.volume_ul:g} uL water into {well.ref}"

    def estimate(self, b: Books, position: XY) -> tuple[float, XY]:
        return self.volume_ul / PipetteConfig.of(b.cfg).pump_ul_s + RINSE_STIR_S, position

    def run(self, b: StepRun) -> None:
        fill(b.lab, b.vessel, self.volume_ul)


class Blank(Step):
    """Dark and blank references of the vessel's current (clear) contents."""

    kind: Literal["blank"]
    n: int = Field(10, ge=1, le=100)

    def book(self, b: Books) -> str:
        well = b.deck.well(b.vessel)
        dyes = dye_volumes(b.deck, well)
        if sum(dyes.values()) > BLANK_DYE_TRACE * well.volume_ul or well.volume_ul <= 0:
            raise Refused(f"blank: {well.ref} must hold clear water (dye below {BLANK_DYE_TRACE:.1%}), holds "
                          f"{fmt_contents(well.contents) or 'nothing'}", code="not_blank")
        return f"dark and blank of {well.ref}"

    def estimate(self, b: Books, position: XY) -> tuple[float, XY]:
        return 2 * self.n * READING_S, position

    def run(self, b: StepRun) -> None:
        self.book(Books(b.lab.deck, b.cfg, b.vessel))  # refuses a vessel that is not clear water
        b.lab.sensor.dark(n=self.n)
        b.lab.sensor.blank(n=self.n)
        if b.seen is not None:  # what is read next is compared with the blank itself
            b.seen.pop(b.vessel, None)


class ReferenceDye(Step):
    """The vessel holds a known dilution of one dye now: store its absorbance per unit fraction (for RYB)."""

    kind: Literal["reference_dye"]
    dye: DyeName
    n: int = Field(10, ge=1, le=100)

    def book(self, b: Books) -> str:
        well = b.deck.well(b.vessel)
        dyes = dye_volumes(b.deck, well)
        traces = {d: v for d, v in dyes.items() if d != self.dye and v > 0.01 * dyes.get(self.dye, 0.0)}
        if self.dye not in dyes or traces:
            raise Refused(f"reference_dye: {well.ref} must hold {self.dye} in water only, holds "
                          f"{fmt_contents(well.contents) or 'nothing'}", code="not_a_dilution")
        return f"{self.dye} reference at fraction {reference_fraction(b.deck, well, self.dye):.4f}"

    def estimate(self, b: Books, position: XY) -> tuple[float, XY]:
        return self.n * READING_S, position

    def run(self, b: StepRun) -> None:
        deck = b.lab.deck
        self.book(Books(deck, b.cfg, b.vessel))
        b.lab.sensor.reference_dye(self.dye, reference_fraction(deck, deck.well(b.vessel), self.dye), n=self.n)


STEP_TYPES: tuple[type[Step], ...] = (Transfer, Mix, Measure, Wait, Pause, Empty, Fill, Blank, ReferenceDye)
KINDS = tuple(t.model_fields["kind"].annotation.__args__[0] for t in STEP_TYPES)
PUMPED = (Empty, Fill)  # the kinds that need the vessel's pumps


def dye_volumes(deck: Deck, well: Well) -> dict[str, float]:
    """The well's contents by dye (water and undyed liquids dropped)."""
    out: dict[str, float] = {}
    for liquid, v in well.contents.items():
        dye = deck.spec.liquids[liquid].dye if liquid in deck.spec.liquids else liquid
        if dye != "water":
            out[dye] = out.get(dye, 0.0) + v
    return out


def reference_fraction(deck: Deck, well: Well, dye: str) -> float:
    return dye_volumes(deck, well).get(dye, 0.0) / well.volume_ul


def fmt_contents(contents: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.0f} uL" if v >= 1 else f"{k} {v:.2g} uL" for k, v in contents.items() if v > 1e-6)
