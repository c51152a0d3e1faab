"""The simulated bench's one physical world: where the tip is, actuators, tips, true liquids, stirring.

The device simulators (printer, relay board, sensors) are views onto this world; it keeps the true
contents of every vessel, which tests compare with what the services believe.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ...shared.deck import Deck, Well
from .clock import Clock
from .slosh import Slosh
from .toolhead_sim import Segment

# The simulated vessel's physics: what its drain pump's intake cannot reach. The lab layer books the same
# figure (lab/vessel.py) as a measured property of the real vessel; the simulator does not import it.
DRAIN_DEAD_UL = 10.0

DISPENSE_CV = 0.0025  # per-actuation volume error (published gravimetric CV 0.18-0.30 %)


@dataclass
class Actuator:
    """A linear actuator on two relays: `extend` on drives out, `retract` on drives in, at `speed`."""

    stroke_mm: float
    speed_mm_s: float
    pos_mm: float = 0.0
    extend: bool = False
    retract: bool = False
    t: float = 0.0

    def advance(self, now: float) -> float:
        """Integrate to `now`; returns the travel (positive = extended)."""
        dt = max(0.0, now - self.t)
        self.t = max(self.t, now)  # a change stamped before the last one moves nothing (never twice)
        direction = (1 if self.extend else 0) - (1 if self.retract else 0)
        if direction == 0 or dt == 0:
            return 0.0
        new = min(self.stroke_mm, max(0.0, self.pos_mm + direction * self.speed_mm_s * dt))
        moved = new - self.pos_mm
        self.pos_mm = new
        return moved


@dataclass
class Tip:
    rack_well: str
    liquid: dict[str, float] = field(default_factory=dict)  # what it holds, uL per liquid
    air_ul: float = 0.0

    @property
    def liquid_ul(self) -> float:
        return sum(self.liquid.values())


@dataclass
class Mixing:
    """A vessel's optical homogeneity: fresh additions settle towards the mixed state."""

    seen: dict[str, float] = field(default_factory=dict)  # what the sensor's light path 'sees'
    t: float = 0.0


class World:
    def __init__(self, deck: Deck, clock: Clock, seed: int = 0, full_ul: float = 1000.0,
                 stroke_mm: float = 30.0, speed_mm_s: float = 15.0, eject_stroke_mm: float = 50.0,
                 pump_ul_s: float = 4000.0, drop_accel: float = 5000.0, drop_ul: float = 2.0) -> None:
        self.deck = deck
        self.clock = clock
        # A stream per kind of chance, each drawn in an order the bench's commands fix: the n-th actuation's
        # volume error and the n-th aspiration's loss depend on the seed only, not on how many readings the
        # sensors (each its own stream: `noise`) have streamed meanwhile.
        self.seed = seed
        self.dispense_rng = np.random.default_rng([seed, 1])
        self.blockage_rng = np.random.default_rng([seed, 7])
        self.lock = threading.RLock()
        self.position: Callable[[], tuple[float, float, float]] = lambda: (0.0, 0.0, 505.0)
        # Where the tip was at a given moment: a relay frame read late must act where the tip was then.
        self.position_at: Callable[[float], tuple[float, float, float]] = lambda t: self.position()
        self.plunger = Actuator(stroke_mm, speed_mm_s)
        self.ejector = Actuator(eject_stroke_mm, speed_mm_s)
        self.full_ul = full_ul
        self.tip: Tip | None = None
        self.stirring = False
        self.tip_blockage = 0.0  # mean fraction of each aspiration lost (a partly blocked tip, erratic)
        self.led_dead = False  # injected: the sensor's LED does not light (a broken wire, a dead LED)
        self.mixing: dict[str, Mixing] = {}
        self._drain = self._rinse = False
        self._pump_t = 0.0
        self.pump_ul_s = pump_ul_s
        self.log: list[dict] = []  # what physically happened, for tests and the twin
        self.slosh = Slosh(deck, drop_accel, drop_ul)
        self.initial = deck.snapshot()  # the deck as its file sets it up: what a person's reset makes again
        self.on_change: Callable[[], None] | None = None  # after every physical change (the bench keeps it on disk)

    def _changed(self) -> None:
        if self.on_change is not None:
            self.on_change()

    # ----------------------------------------------------------------- what outlives the bench's process
    def snapshot(self) -> dict:
        """What a real bench keeps when its software stops: every well's liquid, the racks' tips, the tip on the
        cone and what it holds, where the plunger and the ejector stand."""
        with self.lock:
            tip = self.tip
            return {**self.deck.snapshot(), "plunger_mm": self.plunger.pos_mm, "ejector_mm": self.ejector.pos_mm,
                    "tip": None if tip is None else {"rack_well": tip.rack_well, "liquid": dict(tip.liquid),
                                                     "air_ul": tip.air_ul}}

    def restore(self, snap: dict) -> None:
        """The bench as a snapshot left it (the liquids fully mixed by now)."""
        with self.lock:
            self.deck.restore(snap)
            self.plunger.pos_mm = float(snap.get("plunger_mm", 0.0))
            self.ejector.pos_mm = float(snap.get("ejector_mm", 0.0))
            t = snap.get("tip")
            self.tip = None if t is None else Tip(t["rack_well"], {k: float(v) for k, v in t["liquid"].items()},
                                                  float(t.get("air_ul", 0.0)))
            self.mixing.clear()

    def reset_deck(self) -> None:
        """A person sets the deck up again as its file says: every rack full, every well filled or emptied."""
        with self.lock:
            self.deck.restore(self.initial)
            self.mixing.clear()
            self.log.append({"t": self.clock.now(), "kind": "deck_reset"})
            self._changed()

    def refill_tips(self, rack: str | None = None) -> int:
        """A person puts full racks back (`rack`: that one)."""
        with self.lock:
            freed = self.deck.refill_tips(rack)
            self.log.append({"t": self.clock.now(), "kind": "tips_refilled", "rack": rack, "freed": freed})
            self._changed()
            return freed

    # ----------------------------------------------------------------- geometry
    def _where(self, at: float | None) -> tuple[float, float, float]:
        return self.position() if at is None else self.position_at(at)

    def well_under_tip(self, at: float | None = None) -> Well | None:
        x, y, _ = self._where(at)
        return self.deck.well_at(x, y)

    def submerged_in(self, at: float | None = None) -> Well | None:
        w = self.well_under_tip(at)
        if w is None or w.labware in {lw.name for lw in self.deck.of_kind("tiprack")}:
            return None
        z = self._where(at)[2]
        return w if z < w.level_z() - 0.2 else None

    # ----------------------------------------------------------------- tips
    def tick(self) -> None:
        """Pick up a tip when the bare cone is pushed onto one in a rack."""
        with self.lock:
            if self.tip is not None:
                return
            w = self.well_under_tip()
            if w is None or self.deck.labware[w.labware].kind != "tiprack":
                return
            if w.ref in self.deck.used_tips:
                return
            if self.position()[2] <= w.z_bottom + 0.5:
                self.deck.use_tip(w)
                self.tip = Tip(rack_well=w.ref)
                self.log.append({"t": self.clock.now(), "kind": "tip_attached", "tip": w.ref})
                self._changed()

    # ----------------------------------------------------------------- relays drive actuators
    # The relay board says when each change happened (`at`, device time): the travel between two changes
    # is the time between their frames, not between when this process got to read them.
    def set_plunger(self, extend: bool, retract: bool, at: float | None = None) -> None:
        self.position()  # the moves made so far shake the liquid first (the toolhead reports them)
        with self.lock:
            moved = self.plunger.advance(self.clock.now() if at is None else at)
            self._plunger_moved(moved, at)
            self.plunger.extend, self.plunger.retract = extend, retract
            self._changed()

    def set_ejector(self, extend: bool, retract: bool, at: float | None = None) -> None:
        self.position()  # the moves made so far shake the liquid first (the toolhead reports them)
        with self.lock:
            self.ejector.advance(self.clock.now() if at is None else at)
            if self.ejector.pos_mm >= self.ejector.stroke_mm - 1e-6 and self.tip is not None:
                self._drop_tip(at)
            self.ejector.extend, self.ejector.retract = extend, retract
            self._changed()

    def set_pumps(self, drain: bool, rinse: bool, at: float | None = None) -> None:
        """Drain (to waste) and rinse (water in) pumps on the sensor's vessel."""
        self.position()  # the moves made so far shake the liquid first (the toolhead reports them)
        with self.lock:
            now = self.clock.now() if at is None else at
            vessel = self.deck.sensor_vessel()
            if vessel is not None:
                dt = now - self._pump_t
                if self._drain and dt > 0:
                    self._settle(vessel, now)
                    vessel.take(max(0.0, min(vessel.volume_ul - DRAIN_DEAD_UL, self.pump_ul_s * dt)))
                    self._disturb(vessel, at=now)
                if self._rinse and dt > 0:
                    room = vessel.capacity_ul - vessel.volume_ul
                    self.add(vessel, {"water": max(0.0, min(room, self.pump_ul_s * dt))}, now)
            self._drain, self._rinse, self._pump_t = drain, rinse, now
            self._changed()

    def set_stirrer(self, on: bool, at: float | None = None) -> None:
        self.position()  # the moves made so far shake the liquid first (the toolhead reports them)
        with self.lock:
            self._settle_all(at)
            self.stirring = on

    def _plunger_moved(self, moved_mm: float, at: float | None = None) -> None:
        if moved_mm == 0:
            return
        nominal = abs(moved_mm) / self.plunger.stroke_mm * self.full_ul
        vol = max(0.0, nominal * (1 + self.dispense_rng.normal(0, DISPENSE_CV)))
        tip = self.tip
        if tip is None:
            return  # the bare cone moves air
        if moved_mm < 0:  # retracting: draw up
            well = self.submerged_in(at)
            if well is None:
                tip.air_ul += vol
                self.log.append({"t": self.clock.now(), "kind": "aspirate_air", "ul": vol})
                return
            # A partly blocked tip draws erratically: each aspiration loses U(0, 2b) of its volume.
            lost = min(0.95, self.blockage_rng.uniform(0, 2 * self.tip_blockage)) if self.tip_blockage > 0 else 0.0
            drawn = min(vol * (1 - lost), well.volume_ul)
            parts = well.take(drawn)
            for k, v in parts.items():
                tip.liquid[k] = tip.liquid.get(k, 0.0) + v
            tip.air_ul += vol - drawn
            self._disturb(well, at=at)
            self.log.append({"t": self.clock.now(), "kind": "aspirate", "from": well.ref, "ul": drawn})
        else:  # extending: expel, air first only if it was drawn last (ignored: liquid leaves)
            out = min(vol, tip.liquid_ul)
            total = tip.liquid_ul
            parts = {k: v * out / total for k, v in tip.liquid.items()} if total > 0 else {}
            for k in list(tip.liquid):
                tip.liquid[k] -= parts.get(k, 0.0)
                if tip.liquid[k] <= 1e-9:
                    del tip.liquid[k]
            tip.air_ul = max(0.0, tip.air_ul - (vol - out))
            if not parts:
                return
            well = self.well_under_tip(at)
            if well is None:
                self.log.append({"t": self.clock.now(), "kind": "spill", "ul": out})
                return
            self.add(well, parts, at)
            self.log.append({"t": self.clock.now(), "kind": "dispense", "into": well.ref, "ul": out})

    def _drop_tip(self, at: float | None = None) -> None:
        tip = self.tip
        assert tip is not None
        well = self.well_under_tip(at)
        if well is not None and tip.liquid:
            well.add(tip.liquid)
        self.log.append({"t": self.clock.now(), "kind": "tip_ejected", "into": well.ref if well else None})
        self.tip = None

    # ----------------------------------------------------------------- the printer's moves shake liquid
    def moved(self, seg: Segment) -> None:
        """A move the printer made: liquid over the rims of the vessels on the bed (Y), a drop off the tip (X, Z)."""
        with self.lock:
            for ref, ul in self.slosh.spills(seg).items():
                well = self.deck.well(ref)
                self._settle(well, seg.t_end)
                well.take(ul)
                self._disturb(well, at=seg.t_end)
                self.log.append({"t": seg.t_end, "kind": "sloshed_out", "from": ref, "ul": ul})
                self._changed()
            tip = self.tip
            if tip is not None and tip.liquid_ul > 0 and self.slosh.drop_falls(seg):
                out = min(self.slosh.drop_ul, tip.liquid_ul)
                parts = {k: v * out / tip.liquid_ul for k, v in tip.liquid.items()}
                for k, v in parts.items():
                    tip.liquid[k] -= v
                    if tip.liquid[k] <= 1e-9:
                        del tip.liquid[k]
                below = self.deck.well_at(seg.start[0], seg.start[1])  # it falls as the carriage sets off
                if below is not None and self.deck.labware[below.labware].kind != "tiprack":
                    self.add(below, parts, seg.t0)
                self.log.append({"t": seg.t0, "kind": "drop_fell", "into": below.ref if below else None, "ul": out})
                self._changed()

    # ----------------------------------------------------------------- mixing (for the optics)
    def mixing_time_s(self, well: Well) -> float:
        """Stirred vessels on a running stirrer mix in seconds; everything else by diffusion and convection."""
        on_stirrer = self.deck.labware[well.labware].stirred
        return 3.0 if self.stirring and on_stirrer else 60.0

    def add(self, well: Well, parts: dict[str, float], at: float | None = None) -> None:
        """Liquid arrives in a vessel (at device time `at`, default now): true contents at once, the sensor's
        view as it mixes in."""
        with self.lock:
            self._settle(well, at)
            well.add(parts)
            self._disturb(well, fresh=parts, at=at)

    def noise(self, sensor: str) -> np.random.Generator:
        """A sensor's own stream of reading noise."""
        return np.random.default_rng([self.seed, 2, *sensor.encode()])

    def _settle(self, well: Well, at: float | None = None) -> None:
        now = self.clock.now() if at is None else at
        mx = self.mixing.setdefault(well.ref, Mixing(dict(well.contents), now))
        if now <= mx.t:
            return
        k = 1 - np.exp(-(now - mx.t) / self.mixing_time_s(well))
        keys = set(mx.seen) | set(well.contents)
        mx.seen = {q: mx.seen.get(q, 0.0) + (well.contents.get(q, 0.0) - mx.seen.get(q, 0.0)) * k for q in keys}
        mx.t = now

    def _settle_all(self, at: float | None = None) -> None:
        for ws in self.deck.wells.values():
            for w in ws.values():
                if w.ref in self.mixing:
                    self._settle(w, at)

    def _disturb(self, well: Well, fresh: dict[str, float] | None = None, at: float | None = None) -> None:
        """A fresh addition is not yet in the sensor's light path: it enters as the vessel mixes."""
        now = self.clock.now() if at is None else at
        mx = self.mixing.setdefault(well.ref, Mixing(dict(well.contents), now))
        if fresh is None:  # removal: what stays is as mixed as before, scaled
            total_seen = sum(mx.seen.values()) or 1.0
            f = well.volume_ul / total_seen if total_seen else 1.0
            mx.seen = {k: v * min(1.0, f) for k, v in mx.seen.items()}
        mx.t = max(mx.t, now)

    def seen_contents(self, well: Well) -> dict[str, float]:
        """The contents as the sensor sees them now (settling towards the true mixture)."""
        with self.lock:
            if well.ref not in self.mixing:
                return dict(well.contents)
            self._settle(well)
            return dict(self.mixing[well.ref].seen)

    def truth(self) -> dict:
        with self.lock:
            return {
                "volumes": self.deck.volumes(),
                "tip": None if self.tip is None else {"rack_well": self.tip.rack_well, "liquid": dict(self.tip.liquid),
                                                     "air_ul": self.tip.air_ul},
                "used_tips": sorted(self.deck.used_tips),
                "position": list(self.position()),
                "plunger_mm": self.plunger.pos_mm,
                "ejector_mm": self.ejector.pos_mm,
                "stirring": self.stirring,
                "losses": [e for e in self.log if e["kind"] in ("sloshed_out", "drop_fell", "spill")],
                "time": self.clock.now(),
            }
