"""The rainbot deck as a PyLabRobot deck: one resource per labware, one well or tip spot per well, where the
rainbot deck has it (printer mm), each well's and tip's tracker set from the tracked deck. The rainbot deck
stays the truth for every move; PyLabRobot's resources are what a script names them by.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

from pylabrobot.resources import Container, Coordinate, Plate, Tip, TipRack, TipSpot, Trash
from pylabrobot.resources import Deck as PlrDeck
from pylabrobot.resources import Well as PlrWell
from pylabrobot.resources.well import CrossSectionType

from ..shared.deck import Deck, Labware, Well


def _name(lw: Labware, w: Well) -> str:
    """A well's PyLabRobot name: its own name on the deck ("red"), else PyLabRobot's way (plate_A1)."""
    return w.alias or f"{lw.name}_{w.name}"


class PlrView:
    """A PyLabRobot deck built from a rainbot deck, and which rainbot well each of its resources is."""

    def __init__(self, deck: Deck, tip_fitting_mm: float = 8.0) -> None:
        lim = deck.limits  # PyLabRobot's deck coordinates are the printer's (mm): a move_channel_x(x) goes to x
        self.deck = PlrDeck(size_x=lim.x.max, size_y=lim.y.max, size_z=lim.z.max, name="rainbot")
        self.ref: dict[str, str] = {}  # PyLabRobot resource name -> rainbot well ref
        for lw in deck.labware.values():
            wells = list(deck.wells[lw.name].values())
            x0, y0, _x1, _y1 = lw.footprint
            z0 = min(w.z_bottom for w in wells)
            at = Coordinate(x0, y0, z0)
            if lw.kind == "waste":  # PyLabRobot drops tips into the deck's resource named "trash"
                self._single(Trash, "trash", lw, wells[0], at, z0)
            elif len(wells) == 1 and wells[0].alias is None:
                self._single(Container, lw.name, lw, wells[0], at, z0)
            elif lw.kind == "tiprack":
                self._rack(lw, wells, at, z0, tip_fitting_mm)
            else:
                self._plate(lw, wells, at, z0)
        self.sync(deck)

    def _single(self, cls: type, name: str, lw: Labware, w: Well, at: Coordinate, z0: float) -> None:
        hx, hy = w.half_extent
        res = cls(name, size_x=2 * hx, size_y=2 * hy, size_z=lw.top - z0, max_volume=w.capacity_ul)
        self.deck.assign_child_resource(res, location=Coordinate(at.x + w.x - hx - lw.footprint[0],
                                                                 at.y + w.y - hy - lw.footprint[1], at.z))
        self.ref[name] = w.ref

    def _plate(self, lw: Labware, wells: list[Well], at: Coordinate, z0: float) -> None:
        items = []
        for w in wells:
            hx, hy = w.half_extent
            items.append(PlrWell(_name(lw, w), size_x=2 * hx, size_y=2 * hy, size_z=w.z_top - w.z_bottom,
                                 max_volume=w.capacity_ul, cross_section_type=CrossSectionType.CIRCLE
                                 if w.diameter is not None else CrossSectionType.RECTANGLE))
        self._itemized(Plate, lw, wells, items, at, z0)

    def _rack(self, lw: Labware, wells: list[Well], at: Coordinate, z0: float, fitting: float) -> None:
        length = lw.tip_length_mm or 50.0

        def make_tip(name: str) -> Tip:
            return Tip(has_filter=False, total_tip_length=length, maximal_volume=1000.0, fitting_depth=fitting,
                       name=name)

        items = [TipSpot(_name(lw, w), size_x=2 * w.half_extent[0], size_y=2 * w.half_extent[1], make_tip=make_tip)
                 for w in wells]
        self._itemized(TipRack, lw, wells, items, at, z0)

    def _itemized(self, cls: type, lw: Labware, wells: list[Well], items: list[Any], at: Coordinate,
                  z0: float) -> None:
        """A plate or a rack, each item where its well is and named as the rainbot deck names it."""
        x0, y0, x1, y1 = lw.footprint
        res = cls(lw.name, size_x=x1 - x0, size_y=y1 - y0, size_z=lw.top - z0,
                  ordering=OrderedDict((w.name, item.name) for w, item in zip(wells, items, strict=True)))
        for w, item in zip(wells, items, strict=True):
            hx, hy = w.half_extent
            res.assign_child_resource(item, location=Coordinate(w.x - hx - x0, w.y - hy - y0, w.z_bottom - z0))
            self.ref[item.name] = w.ref
        if isinstance(res, TipRack):
            res.fill()  # every spot holds its tip; sync() takes out the ones the tracked deck has used
        self.deck.assign_child_resource(res, location=at)

    def sync(self, deck: Deck, plr: PlrDeck | None = None) -> None:
        """PyLabRobot's trackers (of `plr`, default this view's deck) set to the tracked deck: a used tip gone
        from its spot, each well's volume. After every operation, so both trackers agree whether or not
        PyLabRobot's own tracking is on."""
        plr = plr or self.deck
        by_ref = {w.ref: w for w in deck.all_wells()}
        for name, ref in self.ref.items():
            res = plr.get_resource(name)
            w = by_ref[ref]
            if isinstance(res, TipSpot):
                if ref in deck.used_tips and res.tracker.has_tip:
                    res.tracker.remove_tip(commit=True)
            elif isinstance(res, Container):
                res.tracker.set_volume(min(w.volume_ul, res.max_volume))

    def well(self, resource_name: str) -> str:
        """The rainbot well a PyLabRobot resource is (KeyError: not one of this deck's)."""
        return self.ref[resource_name]
