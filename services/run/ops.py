"""What a client of a live run may ask for, one operation at a time (a PyLabRobot script's aspirate, a notebook's
transfer, the doctor's tip, a campaign's experiment): each kind a typed message, checked whole against the tracked
deck before it is queued (what cannot be done is refused before anything moves, and the run goes on), then run
by the engine as one unit, in the run service, on the deck it owns.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

from pydantic import Field, TypeAdapter, ValidationError

from ...lab import transfer as t
from ...lab.engine import Engine
from ...lab.plans.campaign.campaign import CampaignSpec
from ...lab.plans.campaign.preparation import Preparation
from ...lab.plans.protocol.protocol import AnyStep
from ...lab.plans.protocol.steps import StepRun
from ...shared import messages as m
from ...shared.errors import BadInput, Refused, from_validation
from ..pipette.config import PipetteConfig


@dataclass
class LiveContext:
    """What a live run's operations share: the lab (the owner of the deck), the engine, what the tip holds."""

    lab: Any
    engine: Engine | None = None
    held: tuple[str, float] | None = None  # the source's ref and the uL the tip drew from it
    preparations: dict[str, Preparation] = field(default_factory=dict)  # a campaign's, by its spec

    @property
    def deck(self) -> Any:
        return self.lab.deck

    def tip_on(self) -> bool:
        st = self.lab.state("pipette", timeout=2.0)
        return bool(st is not None and st.data.get("tip"))

    def stage(self, key: str) -> Any:
        assert self.engine is not None
        return lambda stage, **d: self.engine.record({"kind": "stage", "unit": key, "stage": stage, **d})


class Op(m.Args):
    kind: str

    def check(self, ctx: LiveContext) -> None:
        """Everything that can be known before moving; raises BadInput or Refused (nothing moved)."""

    def run(self, ctx: LiveContext, key: str) -> dict[str, Any]:
        raise NotImplementedError


class PickUpTip(Op):
    kind: Literal["pick_up_tip"]
    tip: str | None = None  # a rack's well ("tips:A1"); None: the next fresh tip

    def _well(self, ctx: LiveContext) -> Any:
        deck = ctx.deck
        if self.tip is None:
            return deck.next_tip()
        w = deck.well(self.tip)
        if deck.labware[w.labware].kind != "tiprack":
            raise BadInput(f"tip: {w.ref} is not in a tip rack", field="tip")
        return w

    def check(self, ctx: LiveContext) -> None:
        w = self._well(ctx)
        if w.ref in ctx.deck.used_tips:
            raise Refused(f"{w.ref} was used (the tracked deck): refill the rack (rainbot-svc deck refill-tips)",
                          code="tip_used")
        if ctx.tip_on():
            raise Refused("the cone already holds a tip", code="tip_present")

    def run(self, ctx: LiveContext, key: str) -> dict[str, Any]:
        w = self._well(ctx)
        t.pick_up(ctx.lab, w, lambda: ctx.stage(key)("tip", tip=w.ref))
        return {"tip": w.ref}


class Aspirate(Op):
    kind: Literal["aspirate"]
    source: str
    volume_ul: float = Field(gt=0)

    def check(self, ctx: LiveContext) -> None:
        pc = PipetteConfig.of(ctx.lab.config)
        if ctx.held is not None:
            raise Refused(f"the tip holds {ctx.held[1]:g} uL: dispense it first (one aspiration at a time: the press "
                          "delivers all it drew)", code="tip_full")
        if not pc.min_ul <= self.volume_ul <= pc.max_ul:
            raise BadInput(f"volume_ul: {self.volume_ul:g} uL is outside the pipette's range {pc.min_ul:g}-"
                           f"{pc.max_ul:g} uL", field="volume_ul", code="out_of_range")
        src = ctx.deck.well(self.source)
        if ctx.deck.labware[src.labware].kind == "tiprack":
            raise BadInput(f"source: {src.ref} is a tip rack", field="source")
        t.check_source(src, self.volume_ul)
        if not ctx.tip_on():
            raise Refused("no tip on the cone: pick one up first", code="no_tip")

    def run(self, ctx: LiveContext, key: str) -> dict[str, Any]:
        src = ctx.deck.well(self.source)
        got = t.aspirate(ctx.lab, src, self.volume_ul, lambda ul: ctx.stage(key)("aspirated", ul=ul))
        ctx.held = (src.ref, got)
        return {"drawn_ul": got, "source": src.ref}


class Dispense(Op):
    """All the tip holds into the destination (a press delivers everything it drew)."""

    kind: Literal["dispense"]
    destination: str
    volume_ul: float | None = Field(None, gt=0)  # what the client means to dispense: must be what the tip holds

    def check(self, ctx: LiveContext) -> None:
        if ctx.held is None:
            raise Refused("the tip holds nothing to dispense", code="tip_empty")
        got = ctx.held[1]
        if self.volume_ul is not None and abs(self.volume_ul - got) > max(0.02 * got, 1.0):
            raise Refused(f"dispensing {self.volume_ul:g} of the {got:g} uL held: the press delivers all it drew",
                          code="partial_dispense")
        dst = ctx.deck.well(self.destination)
        if ctx.deck.labware[dst.labware].kind == "tiprack":
            raise BadInput(f"destination: {dst.ref} is a tip rack", field="destination")
        t.check_destination(dst, got)

    def run(self, ctx: LiveContext, key: str) -> dict[str, Any]:
        assert ctx.held is not None
        source, got = ctx.held
        deck = ctx.deck
        dst = deck.well(self.destination)
        t.dispense(ctx.lab, deck.well(source), dst, got, lambda ul: ctx.stage(key)("dispensed", ul=ul))
        ctx.held = None
        return {"dispensed_ul": got, "destination": dst.ref}


class DropTip(Op):
    """The tip into the waste, and what it held booked there (out of its source)."""

    kind: Literal["drop_tip"]

    def check(self, ctx: LiveContext) -> None:
        if not ctx.tip_on():
            raise Refused("no tip on the cone to drop", code="no_tip")

    def run(self, ctx: LiveContext, key: str) -> dict[str, Any]:
        held = ctx.held
        t.discard_tip(ctx.lab, held[1] if held else 0.0)
        if held:
            t.book_part(ctx.deck.well(held[0]), ctx.deck.waste(), held[1])
        ctx.held = None
        return {"discarded_ul": held[1] if held else 0.0}


class MoveTo(Op):
    """The cone to a printer coordinate (mm); an axis left out stays where it is. The gantry refuses it unhomed,
    outside the travel or through labware."""

    kind: Literal["move_to"]
    x: float | None = None
    y: float | None = None
    z: float | None = None

    def run(self, ctx: LiveContext, key: str) -> dict[str, Any]:
        here = ctx.lab.state("gantry", timeout=2.0)
        pos = dict(zip("xyz", here.data["position"] if here is not None else (0.0, 0.0, 0.0), strict=True))
        pos.update({k: v for k, v in (("x", self.x), ("y", self.y), ("z", self.z)) if v is not None})
        return {"position": ctx.lab.gantry.move_to(pos["x"], pos["y"], pos["z"])}


class StepOp(Op):
    """One protocol step (protocols.md: transfer, mix, measure, fill, empty, blank, reference_dye, wait), run as a
    protocol runs it (`lab.transfer` sends a transfer step: it answers with what it moved)."""

    kind: Literal["step"]
    step: dict[str, Any]
    vessel: str = "mix"

    def parsed(self) -> Any:
        try:
            return TypeAdapter(AnyStep).validate_python(self.step)
        except ValidationError as exc:
            raise from_validation(exc, prefix="args.op.step.") from exc

    def check(self, ctx: LiveContext) -> None:
        from ...lab.plans.protocol.steps import Books

        step = self.parsed()
        if step.kind == "pause":
            raise BadInput("step: a pause step belongs in a protocol; a live client waits by itself", field="step")
        if step.kind == "transfer" and (ctx.held is not None or ctx.tip_on()):
            raise Refused("the cone holds a tip: drop it first (a transfer takes a fresh one)", code="tip_present")
        step.book(Books(ctx.deck.clone(), ctx.lab.config, self.vessel))  # refused as the dry run refuses it

    def run(self, ctx: LiveContext, key: str) -> dict[str, Any]:
        step = self.parsed()
        return {"step": step.kind, **(step.run(StepRun(ctx.lab, ctx.engine, ctx.lab.config, self.vessel, key)) or {})}


class _CampaignOp(Op):
    campaign: dict[str, Any]  # the campaign file's settings (lab/plans/campaign/campaign.py)

    def spec(self) -> CampaignSpec:
        try:
            return CampaignSpec.model_validate(self.campaign)
        except ValidationError as exc:
            raise from_validation(exc, prefix="args.op.campaign.") from exc

    def prep(self, ctx: LiveContext) -> Preparation:
        """The campaign's preparation on this cell, one per campaign for the run (it knows the wells it used)."""
        key = hashlib.sha256(json.dumps(self.campaign, sort_keys=True).encode()).hexdigest()[:16]
        if key not in ctx.preparations:
            ctx.preparations[key] = Preparation(ctx.lab, self.spec())
        prep = ctx.preparations[key]
        prep.engine = ctx.engine
        return prep


class References(_CampaignOp):
    """A campaign's dark and blank on this cell; returns where the blank was and the sensor's channels."""

    kind: Literal["references"]
    used_wells: list[str] = Field(default_factory=list, max_length=1000)  # a resumed campaign's, on this cell

    def check(self, ctx: LiveContext) -> None:
        self.prep(ctx)

    def run(self, ctx: LiveContext, key: str) -> dict[str, Any]:
        prep = self.prep(ctx)
        prep.used_wells |= set(self.used_wells)
        where = prep.references()
        return {"where": where, "wavelengths": prep.wavelengths}


class Prepare(_CampaignOp):
    """One formulation made (fresh tips, tracked) and measured: its spectrum, where it is, the channels."""

    kind: Literal["prepare"]
    candidate: list[int] = Field(min_length=1, max_length=64)

    def check(self, ctx: LiveContext) -> None:
        prep = self.prep(ctx)
        prep.check(tuple(self.candidate))

    def run(self, ctx: LiveContext, key: str) -> dict[str, Any]:
        spectrum, where = self.prep(ctx).prepare_and_measure(tuple(self.candidate))
        return {"spectrum": spectrum, "where": where, "wavelengths": self.prep(ctx).wavelengths}


OP_TYPES = (PickUpTip, Aspirate, Dispense, DropTip, MoveTo, StepOp, References, Prepare)
AnyOp = Annotated[PickUpTip | Aspirate | Dispense | DropTip | MoveTo | StepOp | References | Prepare,
                  Field(discriminator="kind")]
KINDS = tuple(o.model_fields["kind"].annotation.__args__[0] for o in OP_TYPES)


def parse_op(data: dict[str, Any]) -> Op:
    """An operation from the bus, validated; an unknown kind or a bad field is named."""
    if not isinstance(data.get("kind"), str) or data["kind"] not in KINDS:
        raise BadInput(f"args.op.kind: one of {', '.join(KINDS)} (got {data.get('kind')!r})", field="args.op.kind")
    try:
        return TypeAdapter(AnyOp).validate_python(data)
    except ValidationError as exc:
        raise from_validation(exc, prefix="args.op.") from exc
