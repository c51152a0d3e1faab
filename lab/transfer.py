"""`Lab.transfer`: one liquid transfer with a fresh tip, refused before any motion if it cannot succeed."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..services.pipette.config import PipetteConfig
from ..shared.deck import Deck, Well
from ..shared.errors import BadInput, Refused

SUBMERGE_MM = 2.0  # the tip end stays this far below the surface after drawing
BOTTOM_GAP_MM = 0.5  # never press the tip onto a vessel's bottom
SETTLE_S = 1.0  # let the liquid finish rising in the tip


def plan_volumes(volume_ul: float, min_ul: float, max_ul: float) -> list[float]:
    """Split a volume into equal aspirations within the pipette's range."""
    if not volume_ul > 0:
        raise BadInput(f"volume_ul: must be > 0, got {volume_ul:g}", field="volume_ul")
    n = 1
    while volume_ul / n > max_ul:
        n += 1
    if volume_ul / n < min_ul:
        raise BadInput(f"volume_ul: {volume_ul:g} uL is outside the pipette's range {min_ul:g}-{max_ul:g} uL",
                       field="volume_ul", code="out_of_range")
    return [volume_ul / n] * n


def check_transfer(deck: Deck, source: str, destination: str, volume_ul: float, min_ul: float,
                   max_ul: float) -> tuple[Well, Well, list[float]]:
    """Everything that can be known before moving: wells exist, volumes, capacity, tips."""
    src = deck.well(source)
    dst = deck.well(destination)
    if src is dst:
        raise BadInput("destination: must differ from the source", field="destination")
    for w, role in ((src, "source"), (dst, "destination")):
        if deck.labware[w.labware].kind == "tiprack":
            raise BadInput(f"{role}: {w.ref} is a tip rack", field=role)
    parts = plan_volumes(volume_ul, min_ul, max_ul)
    check_source(src, volume_ul)
    check_destination(dst, volume_ul)
    if deck.tips_left() < 1:
        raise Refused("out of tips", code="out_of_tips")
    return src, dst, parts


def check_source(src: Well, volume_ul: float) -> None:
    """The source keeps enough below the tip for it to stay submerged once `volume_ul` is drawn."""
    dead = src.area_mm2 * (SUBMERGE_MM + BOTTOM_GAP_MM)  # below this the tip cannot stay submerged
    if src.volume_ul - volume_ul < dead - 1e-6:
        raise Refused(f"{src.ref} holds {src.volume_ul:.0f} uL: too little for {volume_ul:g} uL "
                      f"(keeps {dead:.0f} uL so the tip stays submerged)", code="source_low")


def check_destination(dst: Well, volume_ul: float) -> None:
    if dst.volume_ul + volume_ul > dst.capacity_ul + 1e-6:
        raise Refused(f"{dst.ref} would overflow: {dst.volume_ul:.0f} + {volume_ul:g} > {dst.capacity_ul:g} uL",
                      code="overflow")


def aspirate_z(src: Well, volume_ul: float) -> float:
    """Keep the tip submerged at the level the source will have once the volume is drawn."""
    level_after = src.z_bottom + (src.volume_ul - volume_ul) / src.area_mm2
    return max(src.z_bottom + BOTTOM_GAP_MM, level_after - SUBMERGE_MM)


def book_part(src: Well, dst: Well | None, volume_ul: float) -> dict[str, float]:
    """The tracked deck after one aspirated part reached `dst` (None: discarded to waste)."""
    parts = src.take(volume_ul)
    if dst is not None:
        dst.add(parts)
    return parts


Stage = Callable[..., None]


def _none(*_args: Any, **_kw: Any) -> None:
    return None


def pick_up(lab: Any, tip: Well, taken: Callable[[], None] = _none) -> None:
    """The bare cone onto `tip` (booked used as soon as it is on), then up to safe height."""
    g = lab.gantry
    g.to_well(tip.labware, tip.name, "above")
    g.to_well(tip.labware, tip.name, "bottom")
    lab.pipette.pick_tip(tip.ref)
    lab.deck.use_tip(tip)
    taken()
    g.to_well(tip.labware, tip.name, "above")


def aspirate(lab: Any, src: Well, volume_ul: float, drawn: Callable[[float], None] = _none) -> float:
    """Press, dip to the depth the tracked level gives, release: what the pipette measured it drew (uL)."""
    g, p = lab.gantry, lab.pipette
    p.press(volume_ul)
    g.to_well(src.labware, src.name, z=aspirate_z(src, volume_ul))  # an absolute height from the tracked level
    got = p.release(source=src.ref)["tip_volume_ul"]  # as the pipette measured its press
    drawn(got)
    lab.sleep(SETTLE_S)
    g.to_well(src.labware, src.name, "above")
    return got


def dispense(lab: Any, src: Well, dst: Well, got: float, delivered: Callable[[float], None] = _none
             ) -> dict[str, float]:
    """All the tip holds into `dst` (drawn from `src`), booked; the plunger released in air at safe height."""
    g, p = lab.gantry, lab.pipette
    g.to_well(dst.labware, dst.name, "top", offset=-2.0)
    p.dispense()
    parts = book_part(src, dst, got)  # the tracked deck follows what the pipette did
    delivered(got)
    g.to_well(dst.labware, dst.name, "above")
    p.release()  # in air, at safe height
    return parts


def transfer(lab: Any, source: str, destination: str, volume_ul: float,
             on_stage: Stage | None = None) -> dict[str, Any]:
    """One transfer with a fresh tip. `on_stage(stage, **data)` hears tip / aspirated / dispensed / ejected,
    so a protocol run can log them and resume an interrupted transfer without repeating a dispense."""
    deck: Deck = lab.deck
    pc = PipetteConfig.of(lab.config)
    src, dst, parts = check_transfer(deck, source, destination, volume_ul, pc.min_ul, pc.max_ul)
    note = on_stage or _none
    tip = deck.next_tip()
    pick_up(lab, tip, lambda: note("tip", tip=tip.ref))
    moved: dict[str, float] = {}
    for v in parts:
        got = aspirate(lab, src, v, lambda ul: note("aspirated", ul=ul))
        for k, q in dispense(lab, src, dst, got, lambda ul: note("dispensed", ul=ul)).items():
            moved[k] = moved.get(k, 0.0) + q
    discard_tip(lab)
    note("ejected")
    return {"source": src.ref, "destination": dst.ref, "volume_ul": volume_ul, "tip": tip.ref, "moved": moved}


def discard_tip(lab: Any, held_ul: float = 0.0, pressed: bool = False, tip: bool = True) -> None:
    """Into the waste: expel what the tip holds, release a pressed plunger in air, eject."""
    g, p = lab.gantry, lab.pipette
    waste = lab.deck.waste()
    g.to_well(waste.labware, waste.name, "top", offset=-5.0)
    if pressed:  # pressed before an aspiration that never came, or stopped mid-way: draw air here first
        p.release()
    if held_ul > 0:
        p.dispense()
        p.release()
    if tip:
        p.eject()
    g.to_well(waste.labware, waste.name, "above")


@dataclass(frozen=True)
class Cleared:
    """What clearing the cone discarded: uL, and the source it had been drawn from ("" if none)."""

    ul: float
    source: str


def clear_cone(lab: Any) -> Cleared | None:
    """After a stop: a tip left on the cone (or a pressed plunger) goes to the waste, and what it held is
    booked there on the tracked deck (out of the source it was drawn from). None: the cone was clear."""
    st = lab.state("pipette")
    data = st.data if st is not None else {}
    tip, pressed = bool(data.get("tip")), data.get("plunger_mm", 0) > 0.01
    if not (tip or pressed):
        return None
    held = float(data.get("tip_volume_ul", 0.0))
    discard_tip(lab, held, pressed, tip)
    source = str(data.get("tip_liquid") or "")
    if held > 0 and source:
        deck = lab.deck
        book_part(deck.well(source), deck.waste(), held)
    return Cleared(held, source)
