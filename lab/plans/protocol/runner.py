"""A protocol as a plan for the procedure engine (`lab/engine.py`): one unit per step (each step runs
itself: steps.py), the run log's records replayed onto the deck on resume, and the RYB check read from
the log (said by a subscriber; the exit code computed from the log itself).

The engine owns the run's states, pause/resume/abort, waiting for the operator and recovery. This plan
says what a step does, and rebuilds the tracked deck from the deck as the run found it plus the log:
done steps are booked as the dry run books them, and an interrupted transfer's logged stages are booked
part by part, so a resumed transfer moves only what had not reached its destination.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ....shared.config import BenchConfig
from ....shared.deck import DeckState
from ....shared.errors import BadInput
from ....shared.jsonlog import JsonLog
from ...engine import Document, Engine, Unit
from ...transfer import book_part
from . import protocol as p
from . import steps


def step_key(i: int) -> str:
    return f"step {i}"


class ProtocolPlan:
    def __init__(self, config: BenchConfig, lab: Any, proto: p.Protocol, digest: str) -> None:
        self.config, self.lab, self.proto, self.digest = config, lab, proto, digest
        self.name = proto.name
        self.remaining: dict[int, float] = {}  # an interrupted transfer: what is still to move
        self.engine: Engine | None = None

    # ----------------------------------------------------------------- the plan protocol
    def bind(self, engine: Engine) -> None:
        self.engine = engine

    def header(self) -> Document:
        return {"protocol": self.proto.name, "digest": self.digest, "deck": self.lab.deck.snapshot()}

    def check_log(self, start: Document) -> None:
        if start.get("digest") != self.digest:
            raise BadInput(f"the run log was written by another protocol (digest {start.get('digest')}, this one "
                           f"is {self.digest}; a Python protocol's digest covers the steps it lists, so one that "
                           "lists other steps now cannot say which of them are done)", field="resume")

    def resume(self, records: list[Document]) -> None:
        self._rebuild(records)

    def recovered(self, records: list[Document]) -> None:
        self._rebuild(records)

    def size(self) -> int:
        return len(self.proto.steps)

    def units(self) -> Iterator[Unit]:
        for i, step in enumerate(self.proto.steps, start=1):
            yield Unit(step_key(i), step.kind, functools.partial(self._run_step, i, step))

    # ----------------------------------------------------------------- replay
    def _rebuild(self, records: list[Document]) -> None:
        saved = DeckState(self.config.path(self.config.deck_state)).load()  # the deck-state file as it is now
        deck = self.lab.reload_deck()
        # The deck as the log last wrote it whole: as the run found it, or after a person changed it while the
        # run waited (the engine's `deck` verb); what the log records after that is booked onto it. With no
        # deck-state file (`deck reset`: everything refilled as the deck file says), the deck is its file's.
        ck = max(i for i, r in enumerate(records) if r.get("kind") in ("start", "deck"))
        if saved is None:
            ck = len(records)
            self._say_deck("the deck was reset since the run's last record: the deck as its file says")
        else:
            deck.restore(records[ck]["deck"])
        done = {r["unit"]: i for i, r in enumerate(records) if r.get("kind") == "done"}
        by_unit: dict[str, list[tuple[bool, Document]]] = {}
        for i, r in enumerate(records):
            if r.get("kind") in ("stage", "recovered"):
                by_unit.setdefault(r["unit"], []).append((i > ck, r))
        self.remaining = {}
        for i, step in enumerate(self.proto.steps, start=1):
            key = step_key(i)
            if isinstance(step, steps.Transfer) and key in by_unit:
                left = self._apply_stages(deck, step, by_unit[key])
                if key not in done:
                    self.remaining[i] = left
            elif done.get(key, -1) > ck:
                step.book(steps.Books(deck, self.config, self.proto.vessel))
        if saved is not None and set(saved["used"]) != deck.used_tips:
            # Tips: the file's. A run saves each tip it takes before it logs it, so a tip the file has as used
            # and the log not was taken (never reused); one the log has and the file not was put back by a
            # person (`deck refill-tips` while no run was live).
            refilled = len(deck.used_tips - set(saved["used"]))
            deck.used_tips = set(saved["used"])
            deck.save()
            if refilled:
                self._say_deck(f"{refilled} tips put back since the run's last record (the deck-state file): fresh")

    def _say_deck(self, text: str) -> None:
        if self.engine is not None:
            self.engine.say(text)

    @staticmethod
    def _apply_stages(deck: Any, step: steps.Transfer, records: list[tuple[bool, Document]]) -> float:
        """Book a transfer's logged stages (those flagged: the ones after the deck was last logged whole);
        returns the volume still to move, from all of them."""
        src, dst = deck.well(step.source), deck.well(step.destination)
        moved, open_ul = 0.0, 0.0
        for book, r in records:
            if r.get("stage") == "tip":
                if book:
                    deck.used_tips.add(r["tip"])
            elif r.get("stage") == "aspirated":
                open_ul = r["ul"]
            elif r.get("stage") == "dispensed":
                if book:
                    book_part(src, dst, r["ul"])
                moved, open_ul = moved + r["ul"], 0.0
            elif r.get("kind") == "recovered":
                # After a stop the tip went to the waste with what it held (drawn from this step's source,
                # even when the stop came before the aspiration was logged). What an aspiration logged held
                # and the tip no longer did reached the destination before the stop (a dispense the stop cut
                # short: the part the plunger pushed out, as the pipette measured its travel).
                discarded = r.get("discarded_ul", 0)
                if discarded > 0 and book:
                    book_part(deck.well(r.get("source") or src.ref), deck.waste(), discarded)
                if open_ul - discarded > 1e-6:
                    if book:
                        book_part(src, dst, open_ul - discarded)
                    moved += open_ul - discarded
                open_ul = 0.0
        return step.volume_ul - moved

    # ----------------------------------------------------------------- a step
    def _run_step(self, i: int, step: steps.Step) -> None:
        """The step runs itself (steps.py); an interrupted transfer moves only what is left."""
        step.run(steps.StepRun(self.lab, self.engine, self.config, self.proto.vessel, step_key(i),
                             remaining_ul=self.remaining.get(i)))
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


def exit_code(state: str, log: str | Path, tolerance_pp: float) -> int:
    """0 done (and its RYB check passed), 3 aborted (the log resumable), 4 done but the check failed: from the
    run's state and its log, never from what a subscriber made of them."""
    if state != "done":
        return 3
    check = ryb_check(log, tolerance_pp)
    return 4 if check is not None and not check.passed else 0
