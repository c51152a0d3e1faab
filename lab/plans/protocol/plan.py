"""The dry run: every step booked on a copy of the deck and estimated (each step books and estimates
itself: steps.py), each problem named with its step. A resumed run books its done steps the same way,
so the dry run, the run and its replay see the same volumes and tips.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ....shared.clock import Clock
from ....shared.config import BenchConfig
from ....shared.deck import Deck
from ....shared.errors import RainbotError
from ...vessel import pumped_vessel
from . import protocol as p
from .steps import PUMPED, Books, fmt_contents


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


def dry_run(proto: p.Protocol, deck: Deck, cfg: BenchConfig) -> DryRun:
    """Every step booked on a copy of the deck; each problem named with its step; nothing moves."""
    deck = deck.clone()
    out = DryRun()
    pos = (0.0, 0.0)
    try:
        if any(isinstance(s, PUMPED) for s in proto.steps):
            pumped_vessel(deck, proto.vessel)
        else:
            deck.well(proto.vessel)
    except RainbotError as exc:
        out.problems.append(f"vessel {proto.vessel!r}: {exc}")
        return out
    books = Books(deck, cfg, proto.vessel)
    for i, step in enumerate(proto.steps, start=1):
        secs, pos = step.estimate(books, pos)
        try:
            what = step.book(books)
        except RainbotError as exc:
            out.problems.append(f"step {i} ({step.kind}): {exc}")
            what = f"PROBLEM: {exc}"
        out.rows.append(Row(i, step.kind, what, secs, len(deck.used_tips), dict(deck.well(proto.vessel).contents)))
    return out


def describe(dry: DryRun, vessel: str, clock: Clock | None = None) -> str:
    lines = [f"{'step':>4}  {'kind':13} {'est s':>7}  {'tips':>4}  what / {vessel} after"]
    for r in dry.rows:
        lines.append(f"{r.step:>4}  {r.kind:13} {r.seconds:7.0f}  {r.tips_used:>4}  {r.what}")
        lines.append(f"{'':34}{vessel}: {fmt_contents(r.vessel) or 'empty'}")
    tips = dry.rows[-1].tips_used if dry.rows else 0
    when = f"estimated duration {dry.seconds / 60:.1f} min of bench time (a real bench's wall clock)"
    if clock is not None and clock.scale != 1.0:
        when += f"; this bench runs at x{clock.scale:g}: {clock.wall(dry.seconds) / 60:.1f} min of wall time"
    lines.append(f"{when}; tips used {tips}")
    return "\n".join(lines)
