"""A live run: its units are what a client process asks for, one operation at a time (ops.py), while that client
lives. The client holds a liveliness token (Keys.run_client); when it dies or goes silent the run pauses at the
unit in hand (that unit finishes: the bench is left at a boundary, its state booked), waits for the operator, and
nothing more moves. An operator's resume continues the run if the client is back, or clears the cone (booked)
and ends the run if it is not.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from typing import Any

from ...lab.engine import Aborted, Document, Engine, Unit
from ...shared.errors import RainbotError, Refused
from .ops import LiveContext, Op

WAIT_S = 0.2  # how often the plan looks for the next operation, an abort or a pause while it has none


class LivePlan:
    def __init__(self, name: str, lab: Any, client_alive: Callable[[], bool]) -> None:
        self.name = name
        self.ctx = LiveContext(lab)
        self.client_alive = client_alive
        self.engine: Engine | None = None
        self.count = 0
        self.ended_why = ""  # why the run ended short (its client gone), for the queue's history
        self._cond = threading.Condition()
        self._next: tuple[int, Op] | None = None  # accepted, not yet started
        self._in_hand: int | None = None
        self._last_seq = 0
        self._closed = False
        self.results: dict[int, tuple[bool, dict[str, Any]]] = {}  # seq -> (ok, result or the error)

    # ----------------------------------------------------------------- the plan protocol
    def bind(self, engine: Engine) -> None:
        self.engine = self.ctx.engine = engine

    def header(self) -> Document:
        return {"script": self.name, "live": True}

    def check_log(self, start: Document) -> None:
        raise RainbotError("a live run cannot be resumed from its log: its client drives it (run the script again)",
                           code="live")

    def resume(self, records: list[Document]) -> None:
        pass

    def recovered(self, records: list[Document]) -> None:
        self.ctx.held = None  # recovery emptied the tip into the waste

    def size(self) -> int:
        return max(1, self.count)

    # ----------------------------------------------------------------- what the client asks (the service's verbs)
    def submit(self, seq: int, op: Op) -> bool:
        """Accept operation `seq` (the one after the last); False: it was accepted before (a retried call)."""
        with self._cond:
            if seq <= self._last_seq:
                return False
            if seq != self._last_seq + 1:
                raise Refused(f"seq: operation {self._last_seq + 1} is next, not {seq}", code="out_of_order",
                              field="seq")
            if self._closed:
                raise Refused("the client closed this run", code="closed")
            busy = self._in_hand or (self._next[0] if self._next else None)
            if busy:
                raise Refused(f"operation {busy} is not finished: wait for it", code="busy")
            self._last_seq = seq  # taken, refused or not: asked again, the same answer
            try:
                op.check(self.ctx)  # refused here: nothing moved, and the run goes on
            except RainbotError as exc:
                self.results[seq] = (False, {"kind": exc.kind, "code": exc.code, "message": exc.message,
                                             "field": exc.field})
                raise
            self._next = (seq, op)
            self._cond.notify_all()
            return True

    def wait(self, seq: int, timeout: float) -> tuple[bool, dict[str, Any]] | None:
        """The outcome of operation `seq` once it has one (None while it is still to come or running)."""
        with self._cond:
            self._cond.wait_for(lambda: seq in self.results, timeout=timeout)
            return self.results.get(seq)

    def close(self) -> None:
        """The client is done: the run ends after what it asked for."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def busy(self) -> bool:
        return self._in_hand is not None or self._next is not None

    # ----------------------------------------------------------------- the units
    def units(self) -> Iterator[Unit]:
        engine = self.engine
        assert engine is not None
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._next is not None or self._closed, timeout=WAIT_S)
                item = self._next
                closed = self._closed
            if engine.abort_requested():
                raise Aborted
            gone = not self.client_alive()
            if gone and not engine.pause_requested():
                engine.request_pause("its client went silent (the process that drove it died, or lost the bus)")
            if engine.pause_requested():
                if not engine.hold_at_boundary(f"before operation {self._last_seq if item else self._last_seq + 1}"):
                    raise Aborted
                if not self.client_alive():  # the operator's resume, and nobody left to drive it
                    engine.recover("client gone")
                    self.ended_why = "its client went silent; the operations it sent are done, the cone cleared"
                    raise Aborted
                continue
            if item is None:
                if closed:
                    return
                engine.note("waiting for the client's next operation")
                continue
            seq, op = item
            with self._cond:
                self._next, self._in_hand = None, seq
            self.count += 1
            yield Unit(f"op {seq}", op.kind, lambda seq=seq, op=op: self._run(seq, op))

    def _run(self, seq: int, op: Op) -> None:
        engine = self.engine
        assert engine is not None
        try:
            result = op.run(self.ctx, f"op {seq}")
        except RainbotError as exc:
            if not engine.wait_on_failure:  # unattended: the client hears why, and the run ends here
                self._done(seq, False, {"kind": exc.kind, "code": exc.code, "message": exc.message,
                                        "field": exc.field})
            raise  # attended: the engine waits for the operator, recovers and runs the unit again
        except Aborted:
            self._done(seq, False, {"kind": "refused", "code": "aborted", "message": "the run was aborted",
                                    "field": None})
            raise
        self._done(seq, True, {**result, "deck": self.ctx.deck.snapshot()})

    def _done(self, seq: int, ok: bool, payload: dict[str, Any]) -> None:
        with self._cond:
            self.results[seq] = (ok, payload)
            if self._in_hand == seq:
                self._in_hand = None
            self._cond.notify_all()

    def fail_pending(self, why: str, code: str = "run_ended") -> None:
        """The run ended: what was accepted and never ran, and anything waited for, hears why."""
        with self._cond:
            for seq in [s for s in (self._in_hand, self._next[0] if self._next else None) if s is not None]:
                self.results.setdefault(seq, (False, {"kind": "refused", "code": code, "message": why,
                                                      "field": None}))
            self._next, self._in_hand = None, None
            self._closed = True
            self._cond.notify_all()
