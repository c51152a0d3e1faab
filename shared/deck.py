"""The deck: labware with positions in printer mm, liquids, tips, and the geometry queries motion needs.

Z values are printer Z at which the pipette's tip end (tip fitted) is at that height, so every
query answers in the coordinates the gantry is commanded in. Rows run along +Y, columns along +X.
"""

from __future__ import annotations

import copy
import json
import math
import re
import string
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Discriminator, Field, Tag, model_validator

from . import labware
from .config import Limits
from .errors import BadInput, Refused
from .jsonlog import write_json_atomic
from .model import Model, read_toml, validate

_WELL = re.compile(r"^([A-Z])(\d{1,2})$")


class LiquidSpec(Model):
    dye: str = "water"  # which optical model the simulator uses ("water" for none)
    stock: float = Field(1.0, ge=0)  # relative stock strength of the dye
    color: str = "#3080ff"  # display colour for the twin


NAME = r"^[A-Za-z][A-Za-z0-9_-]*$"


def opening_area(diameter: float | None, size: tuple[float, float] | None) -> float:
    """A well's opening, mm^2: round (`diameter`) or rectangular (`size`, X by Y)."""
    if diameter is not None:
        return math.pi * (diameter / 2) ** 2
    assert size is not None
    return size[0] * size[1]


class WellSetup(Model):
    """One well's own settings: what protocols call it (`red` for tubes:A1) and what it holds at the start."""

    name: str | None = Field(None, pattern=NAME)
    liquid: str | None = None
    volume_ul: float = Field(0.0, ge=0)


class _LabwareSpec(Model):
    """What every deck entry may say, drawn by hand or from a definition."""

    name: str = Field(min_length=1, pattern=NAME)
    liquid: str | None = None  # initial liquid in every well
    volume_ul: float = Field(0.0, ge=0)  # initial volume in every well
    wells: dict[str, WellSetup] = Field(default_factory=dict)  # per well, by the labware's own well name
    stirred: bool = False
    sensor: bool = False  # the colour sensor looks into this vessel

    @model_validator(mode="after")
    def _contents(self) -> _LabwareSpec:
        if self.volume_ul > 0 and self.liquid is None:
            raise ValueError("volume_ul given without a liquid")
        for wn, ws in self.wells.items():
            if ws.volume_ul > 0 and ws.liquid is None:
                raise ValueError(f"wells.{wn}: volume_ul given without a liquid")
        return self


class DrawnLabware(_LabwareSpec):
    """Labware described by its geometry: a grid of identical wells (or one)."""

    kind: Literal["vessel", "plate", "tiprack", "waste"]
    x: float  # centre of the vessel, or of well A1
    y: float
    z_bottom: float  # tip end touching the inner bottom (tiprack: tip pick height)
    depth: float = Field(gt=0)
    diameter: float | None = Field(None, gt=0)  # round opening; else `size`
    size: tuple[float, float] | None = None  # rectangular opening, X by Y mm
    rows: int = Field(1, ge=1, le=26)
    columns: int = Field(1, ge=1, le=48)
    pitch: float = Field(9.0, gt=0)
    capacity_ul: float | None = Field(None, gt=0)  # per well; default: what the well's geometry holds

    @model_validator(mode="after")
    def _shape(self) -> DrawnLabware:
        if (self.diameter is None) == (self.size is None):
            raise ValueError("give exactly one of diameter or size")
        if self.size is not None and min(self.size) <= 0:
            raise ValueError("size must be positive")
        if self.kind in ("vessel", "waste") and (self.rows, self.columns) != (1, 1):
            raise ValueError(f"a {self.kind} has one well: rows and columns must be 1")
        geometric = self.area_mm2 * self.depth
        if self.capacity_ul is None:
            self.capacity_ul = geometric
        if self.volume_ul > self.capacity_ul:
            raise ValueError(f"volume_ul {self.volume_ul} exceeds capacity_ul {self.capacity_ul}")
        if self.capacity_ul > geometric * 1.001:
            raise ValueError(f"capacity_ul {self.capacity_ul:g} is more than the well holds ({geometric:.0f})")
        return self

    @property
    def area_mm2(self) -> float:
        return opening_area(self.diameter, self.size)


class DefinedLabware(_LabwareSpec):
    """Labware from an Opentrons definition (shared/labware.py), placed on this deck."""

    load: str | None = None  # a Labware Library load name
    version: int | None = Field(None, ge=1)  # of `load`; default its newest
    definition: str | dict[str, Any] | None = None  # a Labware Creator file (relative to the deck file), or itself
    at: tuple[float, float, float]  # where the definition's origin (front-left-bottom corner) sits, printer mm
    rotation: Literal[0, 90, 180, 270] = 0  # counter-clockwise seen from above, about `at`
    kind: Literal["vessel", "plate", "tiprack", "waste"] | None = None  # default: what the definition is
    pick_depth_mm: float | None = Field(None, ge=0, le=20)  # a tip rack's: the cone pressed below the tip's seat

    @model_validator(mode="after")
    def _source(self) -> DefinedLabware:
        if (self.load is None) == (self.definition is None):
            raise ValueError("give exactly one of load (a Labware Library name) or definition (a file)")
        if self.version is not None and self.load is None:
            raise ValueError("version goes with load")
        return self


def _drawn_or_defined(v: Any) -> str:
    if isinstance(v, dict):
        return "<defined>" if "load" in v or "definition" in v else "<drawn>"
    return "<defined>" if isinstance(v, DefinedLabware) else "<drawn>"


LabwareSpec = Annotated[Annotated[DrawnLabware, Tag("<drawn>")] | Annotated[DefinedLabware, Tag("<defined>")],
                        Discriminator(_drawn_or_defined)]


@dataclass(frozen=True)
class Labware:
    """A deck entry as placed: its kind and outline in printer mm (its wells are the deck's)."""

    name: str
    kind: str
    footprint: tuple[float, float, float, float]  # x0, y0, x1, y1
    top: float  # its highest point (printer Z)
    stirred: bool = False
    sensor: bool = False
    tip_length_mm: float | None = None  # a tip rack's tips, as its definition gives them
    title: str = ""  # what it is: the definition's display name


class CarriageSensor(Model):
    """A sensor riding on the carriage: it looks into whichever well is under it (offset from the tip)."""

    dx: float = 0.0
    dy: float = 0.0


class DeckSpec(Model):
    clearance_mm: float = Field(10.0, ge=0)
    safe_z: float | None = None  # travel height; default: highest labware top + clearance
    carriage_sensor: CarriageSensor | None = None  # instead of a fixed vessel marked `sensor = true`
    liquids: dict[str, LiquidSpec] = Field(default_factory=dict)
    labware: list[LabwareSpec] = Field(default_factory=list)


@dataclass
class Well:
    labware: str
    name: str
    x: float
    y: float
    z_bottom: float
    z_top: float
    capacity_ul: float
    diameter: float | None = None  # a round opening, else `size` (X by Y mm)
    size: tuple[float, float] | None = None
    single: bool = False  # the labware's only well: referred to by the labware's name alone
    alias: str | None = None  # its own name on the deck ("red" for tubes:A1): how every record names it
    contents: dict[str, float] = field(default_factory=dict)  # liquid -> uL
    on_change: Callable[[], None] | None = field(default=None, repr=False, compare=False)  # persists the deck

    @property
    def ref(self) -> str:
        if self.alias:
            return self.alias
        return self.labware if self.single else f"{self.labware}:{self.name}"

    @property
    def area_mm2(self) -> float:
        return opening_area(self.diameter, self.size)

    @property
    def half_extent(self) -> tuple[float, float]:
        if self.diameter is not None:
            return self.diameter / 2, self.diameter / 2
        assert self.size is not None
        return self.size[0] / 2, self.size[1] / 2

    def contains(self, x: float, y: float) -> bool:
        """(x, y) is over this well's opening."""
        hx, hy = self.half_extent
        if self.diameter is not None:
            return (x - self.x) ** 2 + (y - self.y) ** 2 <= hx**2
        return abs(x - self.x) <= hx and abs(y - self.y) <= hy

    @property
    def volume_ul(self) -> float:
        return sum(self.contents.values())

    def level_z(self) -> float:
        """Z of the liquid surface (1 uL = 1 mm^3)."""
        return self.z_bottom + self.volume_ul / self.area_mm2

    def add(self, parts: dict[str, float]) -> None:
        for liq, v in parts.items():
            if v > 0:
                self.contents[liq] = self.contents.get(liq, 0.0) + v
        if self.on_change:
            self.on_change()

    def take(self, volume_ul: float) -> dict[str, float]:
        """Remove a volume of the (well-mixed) contents; returns the parts removed."""
        total = self.volume_ul
        if total <= 0:
            return {}
        f = min(1.0, volume_ul / total)
        out = {k: v * f for k, v in self.contents.items()}
        for k in list(self.contents):
            self.contents[k] -= out[k]
            if self.contents[k] <= 1e-9:
                del self.contents[k]
        if self.on_change:
            self.on_change()
        return out

    def clear(self) -> None:
        self.contents.clear()
        if self.on_change:
            self.on_change()


def well_names(rows: int, columns: int) -> list[str]:
    return [f"{string.ascii_uppercase[r]}{c + 1}" for r in range(rows) for c in range(columns)]


def place(spec: DrawnLabware | DefinedLabware) -> tuple[Labware, list[Well]]:
    """A deck entry in printer mm: its outline and its wells (empty), in the order tips are taken."""
    if isinstance(spec, DrawnLabware):
        return _place_drawn(spec)
    return _place_defined(spec)


def _place_drawn(spec: DrawnLabware) -> tuple[Labware, list[Well]]:
    if spec.diameter is not None:
        hx = hy = spec.diameter / 2
    else:
        assert spec.size is not None
        hx, hy = spec.size[0] / 2, spec.size[1] / 2
    one = spec.rows * spec.columns == 1
    wells = []
    for idx, wn in enumerate(well_names(spec.rows, spec.columns)):
        r, c = divmod(idx, spec.columns)
        wells.append(Well(labware=spec.name, name=wn, x=spec.x + c * spec.pitch, y=spec.y + r * spec.pitch,
                          z_bottom=spec.z_bottom, z_top=spec.z_bottom + spec.depth,
                          capacity_ul=spec.capacity_ul or 0.0, diameter=spec.diameter, size=spec.size, single=one))
    if not one:  # a grid's outline: its wells plus half a pitch
        hx, hy = max(hx, spec.pitch / 2), max(hy, spec.pitch / 2)
    outline = (spec.x - hx, spec.y - hy, spec.x + (spec.columns - 1) * spec.pitch + hx,
               spec.y + (spec.rows - 1) * spec.pitch + hy)
    return Labware(spec.name, spec.kind, outline, spec.z_bottom + spec.depth, spec.stirred, spec.sensor,
                   title=spec.name), wells


def _place_defined(spec: DefinedLabware) -> tuple[Labware, list[Well]]:
    if spec.load is not None:
        d = labware.library_definition(spec.load, spec.version)
    elif isinstance(spec.definition, dict):
        d = labware.parse_definition(spec.definition, "definition")
    else:  # load_deck reads a file into the spec; a path left here was never read
        raise BadInput(f"definition: {spec.definition!r} was not read (load the deck with load_deck)",
                       field="definition")
    kind = spec.kind or ("tiprack" if d.tiprack else "vessel" if len(d.wells) == 1 else "plate")
    if (kind == "tiprack") != d.tiprack:
        raise BadInput(f"kind: {d.origin} is {'' if d.tiprack else 'not '}a tip rack, so it cannot be a {kind}",
                       field="kind")
    if kind in ("vessel", "waste") and len(d.wells) != 1:
        raise BadInput(f"kind: a {kind} has one well; {d.origin} has {len(d.wells)}", field="kind")
    if kind == "tiprack" and spec.pick_depth_mm is None:
        raise BadInput("pick_depth_mm: a tip rack needs it (how far below a tip's seat the cone presses to take "
                       "it; measured on this bench, see docs/labware.md)", field="pick_depth_mm")
    ax, ay, az = spec.at
    press = spec.pick_depth_mm or 0.0
    wells = []
    for wn, ws in d.wells.items():
        dx, dy = labware.turn(ws.x, ws.y, spec.rotation)
        size = ws.size if ws.size is None or spec.rotation in (0, 180) else (ws.size[1], ws.size[0])
        bottom = az + ws.z
        wells.append(Well(labware=spec.name, name=wn, x=ax + dx, y=ay + dy,
                          z_bottom=bottom - press if kind == "tiprack" else bottom, z_top=bottom + ws.depth,
                          capacity_ul=ws.capacity_ul, diameter=ws.diameter, size=size, single=len(d.wells) == 1))
    corners = [labware.turn(cx, cy, spec.rotation) for cx in (0.0, d.dimensions[0]) for cy in (0.0, d.dimensions[1])]
    outline = (ax + min(c[0] for c in corners), ay + min(c[1] for c in corners),
               ax + max(c[0] for c in corners), ay + max(c[1] for c in corners))
    top = max(az + d.dimensions[2], *(w.z_top for w in wells))
    return Labware(spec.name, kind, outline, top, spec.stirred, spec.sensor, d.tip_length_mm, d.display_name), wells


class Deck:
    """A validated deck with tracked liquids and tips. Copy it with `clone()` to simulate."""

    def __init__(self, spec: DeckSpec, limits: Limits | None = None, source: str = "deck") -> None:
        self.spec = spec
        self.limits = limits or Limits()
        self.source = source
        self.labware: dict[str, LabwareSpec] = {}
        self.wells: dict[str, dict[str, Well]] = {}
        self.used_tips: set[str] = set()
        self.state: DeckState | None = None  # where used tips and contents persist between processes
        self.watchers: list[Callable[[Deck], None]] = []  # told after each saved change (the owner publishes it)
        self.frozen: str | None = None  # a view of a deck another process owns: why it may not be changed here
        self._build()

    # ----------------------------------------------------------------- construction and validation
    def _err(self, i: int | None, msg: str) -> BadInput:
        where = f"labware[{i}]" if i is not None else "deck"
        return BadInput(f"{self.source}: {where}: {msg}", field=where)

    def _build(self) -> None:
        lim = self.limits
        self.aliases: dict[str, Well] = {}
        for i, spec in enumerate(self.spec.labware):
            if spec.name in self.labware:
                raise self._err(i, f"duplicate labware name {spec.name!r}")
            try:
                lw, wells = place(spec)
            except BadInput as exc:
                raise self._err(i, f"{spec.name}: {exc.message}") from exc
            x0, y0, x1, y1 = lw.footprint
            if x0 < lim.x.min or x1 > lim.x.max or y0 < lim.y.min or y1 > lim.y.max:
                raise self._err(
                    i,
                    f"{lw.name}: footprint x {x0:.1f}..{x1:.1f}, y {y0:.1f}..{y1:.1f} is outside the gantry's "
                    f"travel (x {lim.x.min:g}..{lim.x.max:g}, y {lim.y.min:g}..{lim.y.max:g})",
                )
            low = min(w.z_bottom for w in wells)
            if low < lim.z.min or lw.top > lim.z.max:
                raise self._err(i, f"{lw.name}: z {low:g}..{lw.top:g} outside Z travel "
                                f"({lim.z.min:g}..{lim.z.max:g})")
            for j, other in enumerate(self.labware.values()):
                if _overlap(lw.footprint, other.footprint):
                    raise self._err(i, f"{lw.name} overlaps {other.name} (labware[{j}])")
            self._fill(i, spec, lw, wells)
            self.labware[lw.name] = lw
            self.wells[lw.name] = {w.name: w for w in wells}
        clash = set(self.aliases) & set(self.labware)
        if clash:
            raise self._err(None, f"well name {sorted(clash)[0]!r} is also a labware's name")
        if self.spec.safe_z is not None and self.spec.safe_z < self.highest_top() + self.spec.clearance_mm:
            raise self._err(None, f"safe_z {self.spec.safe_z:g} is below the highest labware top plus clearance "
                            f"({self.highest_top() + self.spec.clearance_mm:g})")
        if self.safe_z > lim.z.max:
            raise self._err(None, f"safe travel height {self.safe_z:g} is above Z travel ({lim.z.max:g})")

    def _fill(self, i: int, spec: DrawnLabware | DefinedLabware, lw: Labware, wells: list[Well]) -> None:
        """The entry's liquids and its wells' own names, each checked."""
        by_name = {w.name: w for w in wells}

        def known(liquid: str | None, where: str) -> None:
            if liquid is not None and liquid not in self.spec.liquids:
                have = ", ".join(sorted(self.spec.liquids)) or "none"
                raise self._err(i, f"{lw.name}: {where}unknown liquid {liquid!r} (liquids defined: {have})")

        known(spec.liquid, "")
        for w in wells:
            if spec.liquid and spec.volume_ul > 0:
                if spec.volume_ul > w.capacity_ul + 1e-6:
                    raise self._err(i, f"{lw.name}: volume_ul {spec.volume_ul:g} exceeds {w.name}'s capacity "
                                    f"({w.capacity_ul:g} uL)")
                w.contents[spec.liquid] = spec.volume_ul
        for wn, setup in spec.wells.items():
            if wn not in by_name:
                raise self._err(i, f"{lw.name}: wells.{wn}: no such well (wells {wells[0].name}..{wells[-1].name})")
            w = by_name[wn]
            known(setup.liquid, f"wells.{wn}: ")
            if setup.liquid and setup.volume_ul > 0:
                if setup.volume_ul > w.capacity_ul + 1e-6:
                    raise self._err(i, f"{lw.name}: wells.{wn}: volume_ul {setup.volume_ul:g} exceeds its capacity "
                                    f"({w.capacity_ul:g} uL)")
                w.contents = {setup.liquid: setup.volume_ul}
            if setup.name is not None:
                if setup.name in self.aliases:
                    raise self._err(i, f"{lw.name}: wells.{wn}: name {setup.name!r} is taken by "
                                    f"{self.aliases[setup.name].labware}:{self.aliases[setup.name].name}")
                w.alias = setup.name
                self.aliases[setup.name] = w

    def clone(self) -> Deck:
        """A copy to simulate on: nothing it does is persisted."""
        saved, self.state = self.state, None
        watchers, self.watchers = self.watchers, []
        try:
            twin = copy.deepcopy(self)
        finally:
            self.state, self.watchers = saved, watchers
        twin.frozen = None  # a copy to simulate on is this process's own
        for w in twin.all_wells():
            w.on_change = None
        return twin

    def all_wells(self) -> list[Well]:
        return [w for ws in self.wells.values() for w in ws.values()]

    def persist(self, state: DeckState) -> None:
        """From now on every tip used and every change of contents is saved to `state`."""
        self.state = state
        for w in self.all_wells():
            w.on_change = self.save

    def freeze(self, why: str) -> None:
        """This deck is a view of one another process owns (the run service): any change here is refused, saying
        `why`, never made silently beside the owner's."""
        self.frozen = why
        for w in self.all_wells():
            w.on_change = self.save

    def _writable(self) -> None:
        if self.frozen is not None:
            raise Refused(self.frozen, code="not_owner")

    def save(self) -> None:
        """Persist the tips and contents now (done after every change when the deck has a state file)."""
        self._writable()
        if self.state is not None:
            self.state.save(self)
            for watch in self.watchers:
                watch(self)

    def snapshot(self) -> dict:
        return {"used": sorted(self.used_tips),
                "contents": {w.ref: dict(w.contents) for w in self.all_wells() if w.contents}}

    def restore(self, snap: dict) -> None:
        """Set tips and contents to a snapshot (refs the deck does not have are refused)."""
        by_ref = {w.ref: w for w in self.all_wells()}
        unknown = [r for r in [*snap.get("used", []), *snap.get("contents", {})] if r not in by_ref]
        if unknown:
            raise BadInput(f"deck state names wells this deck does not have: {', '.join(sorted(unknown)[:5])}",
                           field="deck_state")
        saved, self.state = self.state, None  # one save at the end, not one per well
        try:
            self.used_tips = set(snap.get("used", []))
            for w in self.all_wells():
                w.contents = {k: float(v) for k, v in snap.get("contents", {}).get(w.ref, {}).items()}
        finally:
            self.state = saved
        if self.frozen is None:  # a view takes the owner's state; it saves nothing
            self.save()

    # ----------------------------------------------------------------- queries
    def highest_top(self) -> float:
        return max((lw.top for lw in self.labware.values()), default=self.limits.z.min)

    @property
    def safe_z(self) -> float:
        return self.spec.safe_z if self.spec.safe_z is not None else self.highest_top() + self.spec.clearance_mm

    def well(self, ref: str, well: str | None = None) -> Well:
        """A well by reference: 'mix', 'plate:B3', ('plate', 'B3') or a well's own name ('red')."""
        if ref in self.aliases:  # one well, as a vessel is: its only well is A1
            w = self.aliases[ref]
            if well not in (None, "A1"):
                raise BadInput(f"{ref} names one well ({w.labware}:{w.name}): it has no well {well!r}", field="well")
            return w
        name, _, wn = ref.partition(":")
        wn = well or wn or "A1"
        if name not in self.wells:
            known = ", ".join(sorted([*self.wells, *self.aliases])) or "none"
            raise BadInput(f"unknown labware {name!r} (deck has: {known})", field="labware")
        wells = self.wells[name]
        if wn not in wells:
            names = list(wells)
            raise BadInput(f"{name} has no well {wn!r} (wells {names[0]}..{names[-1]})", field="well")
        return wells[wn]

    def sensor_vessel(self, tip_xy: tuple[float, float] | None = None) -> Well | None:
        """The well the colour sensor looks into: the fixed sensor vessel, or (carriage-mounted) the well
        under the sensor when the tip is at `tip_xy`."""
        cs = self.spec.carriage_sensor
        if cs is not None:
            return None if tip_xy is None else self.well_at(tip_xy[0] + cs.dx, tip_xy[1] + cs.dy)
        for lw in self.labware.values():
            if lw.sensor:
                return next(iter(self.wells[lw.name].values()))
        return None

    def of_kind(self, kind: str) -> list[Labware]:
        return [lw for lw in self.labware.values() if lw.kind == kind]

    def well_at(self, x: float, y: float) -> Well | None:
        """The well whose opening contains (x, y), if any."""
        for wells in self.wells.values():
            for w in wells.values():
                if w.contains(x, y):
                    return w
        return None

    def floor_at(self, x: float, y: float) -> float:
        """The lowest Z the tip end may reach at (x, y): a well's bottom, a labware's top, or Z min."""
        w = self.well_at(x, y)
        if w is not None:
            return w.z_bottom
        floor = self.limits.z.min
        for lw in self.labware.values():
            x0, y0, x1, y1 = lw.footprint
            if x0 <= x <= x1 and y0 <= y <= y1:
                floor = max(floor, lw.top)
        return floor

    def highest_floor(self) -> float:
        """The highest value floor_at can return: every travel at or above it is clear of the deck."""
        bottoms = (w.z_bottom for wells in self.wells.values() for w in wells.values())
        return max(self.highest_top(), max(bottoms, default=self.limits.z.min))

    def check_path(self, start: tuple[float, float, float], end: tuple[float, float, float]) -> None:
        """Refuse a straight move whose tip would pass below a floor (through labware or a well's bottom)."""
        if min(start[2], end[2]) >= self.highest_floor() - 1e-6:
            return  # Z is linear along the move, so no point of it is below the highest floor anywhere
        dist = math.dist(start[:2], end[:2])
        n = max(1, math.ceil(dist / 1.0))
        for i in range(n + 1):
            t = i / n
            x = start[0] + (end[0] - start[0]) * t
            y = start[1] + (end[1] - start[1]) * t
            z = start[2] + (end[2] - start[2]) * t
            floor = self.floor_at(x, y)
            if z < floor - 1e-6:
                w = self.well_at(x, y)
                what = f"the bottom of {w.ref}" if w else "labware"
                raise Refused(
                    f"move to ({end[0]:g}, {end[1]:g}, {end[2]:g}) would take the tip through {what} at "
                    f"({x:.1f}, {y:.1f}, z {z:.1f} < {floor:.1f})",
                    code="collision",
                )

    # ----------------------------------------------------------------- tips
    def tips_left(self) -> int:
        return sum(1 for rack in self.of_kind("tiprack") for w in self.wells[rack.name].values()
                   if w.ref not in self.used_tips)

    def next_tip(self) -> Well:
        for rack in self.of_kind("tiprack"):
            for w in self.wells[rack.name].values():
                if w.ref not in self.used_tips:
                    return w
        raise Refused("out of tips: every tip rack is used up", code="out_of_tips")

    def use_tip(self, w: Well) -> None:
        self._writable()
        self.used_tips.add(w.ref)
        self.save()

    def refill_tips(self, rack: str | None = None) -> int:
        """A person put full racks back (`rack`: that one only); how many tips are fresh again."""
        self._writable()
        racks = [r.name for r in self.of_kind("tiprack")]
        if rack is not None and rack not in racks:
            raise BadInput(f"rack: {rack!r} is not a tip rack on this deck ({', '.join(racks)})", field="rack")
        freed = {w.ref for r in racks if rack in (None, r) for w in self.wells[r].values()} & self.used_tips
        self.used_tips -= freed
        self.save()
        return len(freed)

    def waste(self) -> Well:
        wastes = self.of_kind("waste")
        if not wastes:
            raise Refused("the deck has no waste", code="no_waste")
        return next(iter(self.wells[wastes[0].name].values()))

    def volumes(self) -> dict[str, dict[str, float]]:
        """Contents of every non-empty well, by reference."""
        return {w.ref: dict(w.contents) for ws in self.wells.values() for w in ws.values() if w.contents}


def _overlap(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


class DeckState:
    """What changes on the deck (used tips, every well's contents) in a JSON file beside the bench config,
    so every process (a campaign, a protocol run, a resumed one, a dry run) starts from the deck as it is."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def load(self) -> dict | None:
        try:
            data = json.loads(self.path.read_text())
        except FileNotFoundError:
            return None
        except ValueError as exc:
            raise BadInput(f"{self.path}: unreadable deck state ({exc}); check the deck and run "
                           "'rainbot-svc deck reset'", field="deck_state") from exc
        if not (isinstance(data, dict) and isinstance(data.get("used"), list)
                and isinstance(data.get("contents"), dict)):
            raise BadInput(f"{self.path}: expected {{\"used\": [...], \"contents\": {{...}}}}", field="deck_state")
        return data

    def save(self, deck: Deck) -> None:
        write_json_atomic(self.path, deck.snapshot())

    def clear(self) -> None:
        """Forget everything: the deck is as its file describes it (fresh racks, full tubes)."""
        self.path.unlink(missing_ok=True)


def load_deck(path: str | Path, limits: Limits | None = None, state: str | Path | None = None,
              owner: bool = False) -> Deck:
    """The deck from its file; with `state`, as it is now (tips used, contents): kept so in that file when this
    process is the deck's `owner` (the run service), else a view that refuses every change (read, never written)."""
    spec = validate(DeckSpec, read_toml(path), str(path))
    # A Labware Creator file is read here, once: from then on the deck carries the definition (on the bus too).
    for i, lw in enumerate(spec.labware):
        if isinstance(lw, DefinedLabware) and isinstance(lw.definition, str):
            try:
                lw.definition = labware.file_definition(Path(path).parent / lw.definition).raw
            except BadInput as exc:
                raise BadInput(f"{path}: labware[{i}]: {lw.name}: {exc.message}", field=f"labware[{i}]") from exc
    deck = Deck(spec, limits, source=str(path))
    if state is not None:
        ds = DeckState(state)
        snap = ds.load()
        if not owner:
            deck.freeze(NOT_OWNER)
        if snap is not None:
            deck.restore(snap)
        if owner:
            deck.persist(ds)
    return deck


NOT_OWNER = ("the deck is the run service's (rainbot-svc run-service): change it through its verbs (rainbot-svc "
             "deck ...), or run the work there (rainbot-svc run, lab.transfer), never beside it")
