"""A protocol as a plan for the procedure engine (`lab/engine.py`, in the run service): one unit per step (each
step runs itself: steps.py), and the RYB check read from the log (said by a subscriber; the exit code computed
from the log itself).

The engine owns the run's states, pause/resume/abort, waiting for the operator and recovery. The deck is the run
service's, booked as each part happens and saved on every change: after any stop it already says what moved. What
this plan adds on a resume is what the log knows and the deck cannot: how much of an interrupted transfer still
has to move (its logged stages), and the part of a dispense that a stop cut short, which reached the destination
before the tip went to the waste (booked once, at the recovery, and logged as a stage of its own).
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ....shared.config import BenchConfig
from ....shared.errors import BadInput
from ....shared.jsonlog import JsonLog
from ...engine import Document, Engine, Unit
from ...transfer import book_part
from . import protocol as p
from . import steps


def step_key(i: int) -> str:
    return f"step {i}"


def check_digest(start: Document, digest: str) -> None:
    """Refuse (BadInput) to continue a run whose log another protocol wrote."""
    if start.get("digest") != digest:
        raise BadInput(f"the run log was written by another protocol (digest {start.get('digest')}, this one "
                       f"is {digest}; a Python protocol's digest covers the steps it lists, so one that "
                       "lists other steps now cannot say which of them are done)", field="resume")


class ProtocolPlan:
    def __init__(self, config: BenchConfig, lab: Any, proto: p.Protocol, digest: str) -> None:
        self.config, self.lab, self.proto, self.digest = config, lab, proto, digest
        self.name = proto.name
        self.remaining: dict[int, float] = {}  # an interrupted transfer: what is still to move
        self.seen: dict[str, tuple[list[float], float]] = {}  # each vessel's last reading (lab/senses.py)
        self.engine: Engine | None = None

    # ----------------------------------------------------------------- the plan protocol
    def bind(self, engine: Engine) -> None:
        self.engine = engine

    def header(self) -> Document:
        return {"protocol": self.proto.name, "digest": self.digest, "deck": self.lab.deck.snapshot()}

    def check_log(self, start: Document) -> None:
        check_digest(start, self.digest)

    def resume(self, records: list[Document]) -> None:
        self._remaining(records)

    def recovered(self, records: list[Document]) -> None:
        """After a recovery: the part of a dispense the stop cut short is booked (once), then what is left."""
        self._book_cut_dispense(records)
        self._remaining(self.engine.records() if self.engine is not None else records)

    def size(self) -> int:
        return len(self.proto.steps)

    def wells(self) -> set[str]:
        """The wells its steps draw from or fill (the vessel's steps: its vessel), by their deck refs."""
        deck, refs = self.lab.deck, set()
        for step in self.proto.steps:
            names = [step.source, step.destination] if isinstance(step, steps.Transfer) else \
                [self.proto.vessel] if step.kind in ("empty", "fill", "mix", "measure", "blank", "reference_dye") \
                else []
            for name in names:
                try:
                    refs.add(deck.well(name).ref)
                except BadInput:
                    pass  # the dry run names it
        return refs

    def units(self) -> Iterator[Unit]:
        for i, step in enumerate(self.proto.steps, start=1):
            yield Unit(step_key(i), step.kind, functools.partial(self._run_step, i, step))

    # ----------------------------------------------------------------- what the log knows
    def _transfers(self) -> dict[str, tuple[int, steps.Transfer]]:
        return {step_key(i): (i, st) for i, st in enumerate(self.proto.steps, start=1)
                if isinstance(st, steps.Transfer)}

    def _remaining(self, records: list[Document]) -> None:
        """What each transfer begun and not done still has to move: its volume less what its stages delivered."""
        done = {r["unit"] for r in records if r.get("kind") == "done"}
        moved: dict[str, float] = {}
        for r in records:
            if r.get("kind") == "stage" and r.get("stage") == "dispensed":
                moved[r["unit"]] = moved.get(r["unit"], 0.0) + r["ul"]
        self.remaining = {i: st.volume_ul - moved[key] for key, (i, st) in self._transfers().items()
                          if key in moved and key not in done}

    def _book_cut_dispense(self, records: list[Document]) -> None:
        """A recovery's record, for a transfer whose tip held liquid from an aspiration: what the aspiration drew
        and the tip no longer held reached the destination before the stop (a dispense cut short, as far as the
        plunger travelled by the pipette's measured on-time). The tracked deck is booked with it now, and the log
        says so, so no later recovery books it again."""
        last = next((i for i in range(len(records) - 1, -1, -1) if records[i].get("kind") == "recovered"), None)
        if last is None:
            return
        rec = records[last]
        unit = rec.get("unit")
        if unit not in self._transfers() or any(r.get("unit") == unit and r.get("stage") == "dispensed" and
                                                r.get("cut") for r in records[last + 1:]):
            return
        open_ul = 0.0
        for r in records[:last]:
            if r.get("unit") != unit:
                continue
            if r.get("stage") == "aspirated":
                open_ul = r["ul"]
            elif r.get("stage") == "dispensed" or r.get("kind") == "recovered":
                open_ul = 0.0
        part = open_ul - float(rec.get("discarded_ul", 0.0))
        if part <= 1e-6:
            return
        _, step = self._transfers()[unit]
        deck = self.lab.deck
        book_part(deck.well(step.source), deck.well(step.destination), part)
        if self.engine is not None:
            self.engine.record({"kind": "stage", "unit": unit, "stage": "dispensed", "ul": part, "cut": True})

    # ----------------------------------------------------------------- a step
    def _run_step(self, i: int, step: steps.Step) -> None:
        """The step runs itself (steps.py); an interrupted transfer moves only what is left."""
        step.run(steps.StepRun(self.lab, self.engine, self.config, self.proto.vessel, step_key(i),
                               remaining_ul=self.remaining.get(i), seen=self.seen))
        self.remaining.pop(i, None)


@dataclass(frozen=True)
class RybCheck:
    measurements: int
    mae_pp: float
    passed: bool


def ryb_check(log: str | Path, tolerance_pp: float) -> RybCheck | None:
    """The RYB check over every measurement the run log holds for a done step (the resumed parts included);
    None when the run measured no RYB. Read from the log, so nothing that prints it can change it."""
    records = JsonLog(log).read()
    done = {r["unit"] for r in records if r.get("kind") == "done"}
    rows = [r["ryb"] for r in records if r.get("kind") == "result" and "ryb" in r and r["unit"] in done]
    if not rows:
        return None
    errs = [abs(v) for row in rows for v in row["error_pp"].values()]
    mae = sum(errs) / len(errs)
    return RybCheck(len(rows), mae, mae <= tolerance_pp)


class RybVerdict:
    """A subscriber: at the end of a run, says the RYB check (ryb_check) over the run's log."""

    def __init__(self, tolerance_pp: float, say: Any = print) -> None:
        self.tolerance_pp, self.say = tolerance_pp, say

    def __call__(self, doc: Document) -> None:
        if doc.get("kind") != "summary":
            return
        check = ryb_check(doc["log"], self.tolerance_pp)
        if check is None:
            return
        tol = self.tolerance_pp
        verdict = (f"within the {tol:g} pp tolerance" if check.passed else
                   f"ABOVE the {tol:g} pp tolerance: check the pipetting (tips, calibration) and the references")
        self.say(f"RYB: {check.measurements} measurements, mean absolute error {check.mae_pp:.2f} pp, {verdict}")
