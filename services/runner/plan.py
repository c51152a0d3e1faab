"""What each step does to the tracked deck, and how long it takes: the dry run, and the replay on resume.

`book(step, deck)` applies a completed step's effect (or raises naming the problem); the dry run books
every step on a copy of the deck, and a resumed run books the steps its log says are done, so both
see the same volumes and tips as the run itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ...lab.transfer import SETTLE_S, book_part, check_transfer
from ...lab.vessel import DRAIN_S, RINSE_STIR_S, book_drain, book_fill, check_pumpable, pumped_vessel
from ...shared.clock import Clock
from ...shared.config import BenchConfig
from ...shared.deck import Deck, Well
from ...shared.errors import RainbotError, Refused
from . import protocol as p

BLANK_DYE_TRACE = 0.001  # a rinse leaves traces; a thousandth of the volume is optically nothing


@dataclass
class Row:
    step: int
    kind: str
    what: str
    seconds: float
    tips_used: int
    vessel: dict[str, float]  # the sensed vessel's contents after the step


@dataclass
class DryRun:
    rows: list[Row] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def seconds(self) -> float:
        return sum(r.seconds for r in self.rows)


def dye_volumes(deck: Deck, well: Well) -> dict[str, float]:
    """The well's contents by dye (water and undyed liquids dropped)."""
    out: dict[str, float] = {}
    for liquid, v in well.contents.items():
        dye = deck.spec.liquids[liquid].dye if liquid in deck.spec.liquids else liquid
        if dye != "water":
            out[dye] = out.get(dye, 0.0) + v
    return out


def book(step: p.Step, deck: Deck, cfg: BenchConfig, vessel: str) -> str:
    """Apply a completed step to the tracked deck; returns what it did, in words."""
    pc = cfg.pipette
    if isinstance(step, p.Transfer):
        src, dst, parts = check_transfer(deck, step.source, step.destination, step.volume_ul, pc.min_ul, pc.max_ul)
        deck.use_tip(deck.next_tip())
        for v in parts:
            book_part(src, dst, v)
        return f"{step.volume_ul:g} uL {src.ref} -> {dst.ref}" + (f" ({len(parts)} aspirations)" if len(parts) > 1
                                                                   else "")
    if isinstance(step, p.Empty):
        well = pumped_vessel(deck, vessel)
        book_drain(well)
        if step.rinse_ul > 0:
            check_pumpable(step.rinse_ul, pc.pump_ul_s)
            book_fill(well, step.rinse_ul)
            book_drain(well)
        return f"drain {well.ref}" + (f", rinse {step.rinse_ul:g} uL" if step.rinse_ul else "")
    if isinstance(step, p.Fill):
        well = pumped_vessel(deck, vessel)
        check_pumpable(step.volume_ul, pc.pump_ul_s)
        book_fill(well, step.volume_ul)
        return f"{step.volume_ul:g} uL water into {well.ref}"
    if isinstance(step, p.Blank):
        well = deck.well(vessel)
        dyes = dye_volumes(deck, well)
        if sum(dyes.values()) > BLANK_DYE_TRACE * well.volume_ul or well.volume_ul <= 0:
            raise Refused(f"blank: {well.ref} must hold clear water (dye below {BLANK_DYE_TRACE:.1%}), holds "
                          f"{_fmt(well.contents) or 'nothing'}", code="not_blank")
        return f"dark and blank of {well.ref}"
    if isinstance(step, p.ReferenceDye):
        well = deck.well(vessel)
        dyes = dye_volumes(deck, well)
        traces = {d: v for d, v in dyes.items() if d != step.dye and v > 0.01 * dyes.get(step.dye, 0.0)}
        if step.dye not in dyes or traces:
            raise Refused(f"reference_dye: {well.ref} must hold {step.dye} in water only, holds "
                          f"{_fmt(well.contents) or 'nothing'}", code="not_a_dilution")
        return f"{step.dye} reference at fraction {reference_fraction(deck, well, step.dye):.4f}"
    if isinstance(step, p.Measure):
        well = deck.well(vessel)
        if well.volume_ul <= 0:
            raise Refused(f"measure: {well.ref} is empty", code="empty")
        return f"measure {step.name!r}" + (" (RYB)" if step.ryb else "")
    if isinstance(step, p.Mix):
        deck.well(vessel)
        return f"stir {step.seconds:g} s"
    if isinstance(step, p.Wait):
        return f"wait {step.seconds:g} s"
    if isinstance(step, p.Pause):
        return f"pause: {step.message}"
    raise AssertionError(f"unhandled step {step!r}")


def reference_fraction(deck: Deck, well: Well, dye: str) -> float:
    return dye_volumes(deck, well).get(dye, 0.0) / well.volume_ul


def _fmt(contents: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.0f} uL" if v >= 1 else f"{k} {v:.2g} uL" for k, v in contents.items() if v > 1e-6)


def estimate_s(step: p.Step, deck: Deck, cfg: BenchConfig, position: tuple[float, float]) -> tuple[float, tuple]:
    """Seconds a step takes on the bench (motion at the configured speeds, actuations, pumps)."""
    pc, gc = cfg.pipette, cfg.gantry
    if isinstance(step, p.Transfer):
        try:
            src, dst = deck.well(step.source), deck.well(step.destination)
            tip, waste = deck.next_tip(), deck.waste()
        except RainbotError:
            return 0.0, position
        n = max(1, math.ceil(step.volume_ul / pc.max_ul))
        hops = [(tip.x, tip.y)] + [(src.x, src.y), (dst.x, dst.y)] * n + [(waste.x, waste.y)]
        xy, here = 0.0, position
        for h in hops:
            xy += math.dist(here, h)
            here = h
        dz = deck.safe_z - min(w.z_bottom for w in (tip, src, dst))
        z_s = (2 + 4 * n + 2) * dz / gc.z_speed
        stroke = pc.full_stroke_s
        act = n * (step.volume_ul / n / pc.max_ul * stroke + 3 * (stroke + 0.1) + SETTLE_S) + 2 * pc.eject_stroke_mm / \
            pc.speed_mm_s
        return xy / gc.travel_speed + z_s + act, here
    if isinstance(step, p.Empty):
        return DRAIN_S + (step.rinse_ul / pc.pump_ul_s + RINSE_STIR_S + DRAIN_S if step.rinse_ul else 0.0), position
    if isinstance(step, p.Fill):
        return step.volume_ul / pc.pump_ul_s + RINSE_STIR_S, position
    if isinstance(step, p.Mix | p.Wait):
        return step.seconds, position
    if isinstance(step, p.Blank):
        return 2 * step.n * 0.3, position
    if isinstance(step, p.Measure | p.ReferenceDye):
        return step.n * 0.3, position
    return 0.0, position


def dry_run(proto: p.Protocol, deck: Deck, cfg: BenchConfig) -> DryRun:
    """Every step booked on a copy of the deck; each problem named with its step; nothing moves."""
    deck = deck.clone()
    out = DryRun()
    pos = (0.0, 0.0)
    try:
        if any(isinstance(s, p.Empty | p.Fill) for s in proto.steps):
            pumped_vessel(deck, proto.vessel)
        else:
            deck.well(proto.vessel)
    except RainbotError as exc:
        out.problems.append(f"vessel {proto.vessel!r}: {exc}")
        return out
    for i, step in enumerate(proto.steps, start=1):
        secs, pos = estimate_s(step, deck, cfg, pos)
        try:
            what = book(step, deck, cfg, proto.vessel)
        except RainbotError as exc:
            out.problems.append(f"step {i} ({step.kind}): {exc}")
            what = f"PROBLEM: {exc}"
        out.rows.append(Row(i, step.kind, what, secs, len(deck.used_tips), dict(deck.well(proto.vessel).contents)))
    return out


def describe(dry: DryRun, vessel: str, clock: Clock | None = None) -> str:
    lines = [f"{'step':>4}  {'kind':13} {'est s':>7}  {'tips':>4}  what / {vessel} after"]
    for r in dry.rows:
        lines.append(f"{r.step:>4}  {r.kind:13} {r.seconds:7.0f}  {r.tips_used:>4}  {r.what}")
        lines.append(f"{'':34}{vessel}: {_fmt(r.vessel) or 'empty'}")
    tips = dry.rows[-1].tips_used if dry.rows else 0
    when = f"estimated duration {dry.seconds / 60:.1f} min of bench time (a real bench's wall clock)"
    if clock is not None and clock.scale != 1.0:
        when += f"; this bench runs at x{clock.scale:g}: {clock.wall(dry.seconds) / 60:.1f} min of wall time"
    lines.append(f"{when}; tips used {tips}")
    return "\n".join(lines)
