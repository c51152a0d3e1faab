"""One procedure engine: a protocol run, a live script's operations and a CEID campaign's cell work run on it
alike (as Bluesky's RunEngine runs any plan). It lives in the run service (services/run/), which owns the runs
and the deck of its cell; nothing else runs one.

A plan is a source of units of bench work (a protocol step; a script's operation; a campaign's references or
one experiment), each named by a key in the run log. The engine runs them one at a time, moving along the
state table of lab/states.py:

    starting -> running -> paused | waiting -> resuming -> running ... -> done | aborted | failed

- `pause` and `abort` take effect at the next unit boundary (`abort` at once while paused or waiting).
- A unit that fails (an error reply, a timeout, a lost service, an e-stop) puts the run in `waiting`
  with the error. Only an operator's `resume` continues it, after recovery (nothing latched, the gantry
  homed, a tip left on the cone emptied into the waste and booked), and the unit runs again; what its
  log records say it already did is not done twice. Unattended (`wait_on_failure=False`: a fleet's cell)
  the run ends `failed` there instead, its log resumable.
- Every record is appended to the fsynced run log before the engine goes on; a run resumed from its log
  skips the units the log records as done.
- The process stopping (SIGTERM) leaves the run as it is (Interrupted): no final record, so the run service
  holds it again, waiting for the operator, when it next starts.
- What is shown (the terminal's progress, a protocol's RYB verdict) subscribes to the documents the
  engine emits (`subscribe`; the run service puts them on the bus); a subscriber that fails is logged and
  counted (`subscriber_errors` in the state), never the run's end.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

from ..shared import messages as m
from ..shared.config import BenchConfig
from ..shared.deadman import LeaseHolder
from ..shared.errors import BadInput, EStopped, RainbotError, Refused
from ..shared.identity import received
from ..shared.jsonlog import JsonLog, file_part, file_stamp
from ..shared.keys import Keys
from .states import FINISHED, HELD, LIVE, RunState, check
from .transfer import clear_cone

log = logging.getLogger("rainbot.engine")

__all__ = ["FINISHED", "HELD", "LIVE", "Aborted", "DeckChange", "Engine", "Interrupted", "Plan", "RunState", "Unit"]

Document = dict[str, Any]
Subscriber = Callable[[Document], None]


class DeckChange(m.Args):
    """What a person did to the deck while the run waited: full tip racks put back (`rack`: that one only)."""

    action: Literal["refill-tips"]
    rack: str | None = None


class Aborted(Exception):
    """The operator aborted while a unit was waiting (a wait or a pause step)."""


class Interrupted(Exception):
    """The process holding the run is stopping: the run stays as it is, its log open."""


@dataclass(frozen=True)
class Unit:
    key: str  # names it in the run log: "step 3", "trial 12"
    kind: str  # what it does, for the state and the progress
    run: Callable[[], None]


class Plan(Protocol):
    name: str

    def bind(self, engine: Engine) -> None:
        """The engine the plan runs on: its run log, operator waits and abortable sleeps."""

    def header(self) -> Document:
        """What the run's start record holds besides the plan's name (a digest, the deck as found)."""

    def check_log(self, start: Document) -> None:
        """Refuse (BadInput) a log that another plan wrote."""

    def resume(self, records: list[Document]) -> None:
        """Rebuild what the log says happened (called before the first unit, a fresh run included)."""

    def recovered(self, records: list[Document]) -> None:
        """After a recovery mid-run: bring the plan's bookkeeping in line with the log."""

    def units(self) -> Iterator[Unit]:
        """The units, in order (an adaptive plan decides the next ones as it goes)."""

    def size(self) -> int:
        """How many units the plan expects (for progress)."""


class Host(Protocol):
    """What the engine needs of the service it runs in: its bus session and keys, its clock, its state."""

    config: BenchConfig
    keys: Keys
    clock: Any
    session: Any

    def publish_state(self) -> None: ...

    def ask_publish(self) -> None: ...

    def stopping(self) -> bool: ...


class Engine:
    """One run: its plan, its log, its state (lab/states.py) and the dead-man lease while it runs."""

    name = "run"

    def __init__(self, host: Host, lab: Any, plan: Plan, log_path: str | Path, wait_on_failure: bool = True,
                 run_id: str | None = None, preflight: Callable[[], str | None] | None = None) -> None:
        self.host, self.lab, self.plan = host, lab, plan
        self.config = host.config
        self.clock = getattr(lab, "clock", None) or host.clock  # the run's time is its lab's
        self.log = JsonLog(Path(log_path))
        self.wait_on_failure = wait_on_failure
        self.preflight = preflight  # a check before the first unit (the tracked deck against the world)
        self.state = RunState.STARTING
        self.index = 0  # 1-based position of the unit in hand
        self.kind: str | None = None
        self.message = ""
        self.error: str | None = None
        self._subscribers: list[Subscriber] = []
        self.subscriber_errors = 0  # documents a subscriber failed on (each logged with its traceback)
        self._go = threading.Event()
        self._pause_req = threading.Event()
        self._abort_req = threading.Event()
        self._wake = threading.Event()  # ends a bench sleep: an abort, or the process stopping
        self._pause_why = ""  # who asked for the pause, when a device's fault or a silent client did
        self._held = threading.Lock()  # a deck change and a resume: one, then the other
        self._t0 = time.monotonic()
        # Names this run's records everywhere (the twin's log files); a resumed run keeps its first id.
        self.run_id = run_id or f"{file_part(plan.name, 40)}-{file_stamp()}"
        plan.bind(self)

    # ----------------------------------------------------------------- documents
    def subscribe(self, fn: Subscriber) -> None:
        self._subscribers.append(fn)

    def emit_doc(self, doc: Document) -> None:
        for fn in self._subscribers:
            try:
                fn(doc)
            except Exception:  # a renderer's bug must not stop the bench work, nor go unseen
                self.subscriber_errors += 1
                log.exception("a subscriber (%r) failed on a %r document; the run log has it", fn, doc.get("kind"))

    def record(self, doc: Document) -> None:
        """Append to the run log (first), then tell the subscribers."""
        doc = {**doc, "ts": m.utcnow()}
        self.log.append(doc)
        self.emit_doc(doc)

    def say(self, text: str) -> None:
        self.emit_doc({"kind": "say", "text": text})

    # ----------------------------------------------------------------- state
    @property
    def live(self) -> bool:
        return self.state in LIVE

    def state_data(self) -> dict[str, Any]:
        n = max(1, self.plan.size())  # an adaptive plan's size is an estimate: progress stops at 1
        done = min(n, self.index - 1 if self.state != RunState.DONE else n)
        return {"plan": self.plan.name, "state": str(self.state), "step": self.index, "steps": self.plan.size(),
                "kind": self.kind, "progress": round(max(0, done) / n, 4),
                "paused": self.state == RunState.PAUSED, "waiting_for_operator": self.state == RunState.WAITING,
                "pause_requested": self._pause_req.is_set(), "abort_requested": self._abort_req.is_set(),
                "message": self.message, "error": self.error, "log": str(self.log.path),
                "run_id": self.run_id, "subscriber_errors": self.subscriber_errors}

    def _set(self, state: RunState, message: str = "", error: str | None = None) -> None:
        self.state = check(self.state, state)  # IllegalTransition (named, logged) leaves the state as it was
        self.message, self.error = message, error
        self.host.publish_state()

    # ----------------------------------------------------------------- what an operator asks (the service's verbs)
    def request_pause(self, why: str = "") -> None:
        """Pause at the next unit boundary (`why`: who asked, when it was not an operator)."""
        if self.state in FINISHED:
            raise Refused(f"the run is {self.state}", code="finished")
        if why and not self._pause_req.is_set():
            self._pause_why = why
            self.say(f"  pausing at the next step: {why}")
        self._pause_req.set()
        self.host.ask_publish()

    def request_resume(self) -> dict[str, Any]:
        """Continue a paused run, or one waiting for the operator."""
        if self.state not in HELD and not self._pause_req.is_set():
            raise Refused(f"nothing to resume: the run is {self.state}", code="not_paused")
        latched = self.lab.latched()
        if latched:
            raise Refused(f"{', '.join(latched)} still latched by the e-stop: reset first (rainbot-svc reset all), "
                          "then resume", code="latched")
        return self._release(self._pause_req.clear)

    def request_abort(self) -> dict[str, Any]:
        """Stop at the next unit boundary (at once, if paused or waiting); the log stays resumable."""
        if self.state in FINISHED:
            raise Refused(f"the run is {self.state}", code="finished")

        def abort() -> None:
            self._abort_req.set()
            self._wake.set()

        return self._release(abort)

    def interrupt(self) -> None:
        """The process is stopping: whatever the run waits on ends (it raises Interrupted, its log left open)."""
        self._wake.set()
        self._go.set()

    def change_deck(self, args: DeckChange) -> dict[str, Any]:
        """The run owns the deck it tracks: a change made while it is paused or waiting is applied to that deck
        (saved, and on the bus) and written to the run log with the deck as it now is, so a resumed run keeps it."""
        with self._held:
            if self.state not in HELD:
                raise Refused(f"the run is {self.state}: pause it first (rainbot-svc run-ctl pause), change the "
                              "deck, then resume", code="not_paused")
            deck = self.lab.deck
            freed = deck.refill_tips(args.rack)
            self.record({"kind": "deck", "action": args.action, "rack": args.rack, "freed": freed,
                         "deck": deck.snapshot()})
        return {"freed": freed, "tips_left": deck.tips_left()}

    def _release(self, before_go: Callable[[], None]) -> dict[str, Any]:
        """Wake a waiting run; answer with the state it moved to (the run loop looks every 0.2 s)."""
        held = self.state
        with self._held:
            before_go()
            self._go.set()
        deadline = time.monotonic() + 2.0
        while self.state == held and held in HELD and time.monotonic() < deadline:
            time.sleep(0.02)
        return self.state_data()

    # ----------------------------------------------------------------- what plans call
    def wait_for_operator(self, state: RunState, message: str, error: str | None = None) -> bool:
        """Block until resume (True) or abort (False); Interrupted when the process stops meanwhile."""
        self._go.clear()
        self._set(state, message, error)
        self.emit_doc({"kind": "operator", "state": str(state), "message": message, "error": error})
        while not self._go.wait(0.2) or self.host.stopping():
            if self.host.stopping():  # the process is stopping (SIGTERM): the log stays open, resumable
                raise Interrupted
        if self._abort_req.is_set():
            return False
        self._set(RunState.RESUMING, f"resumed: {message}")
        return True

    def pause_here(self, message: str) -> None:
        """A plan's own pause (a protocol's pause step): wait for the operator, or raise Aborted."""
        if not self.wait_for_operator(RunState.WAITING, message):
            raise Aborted

    def pause_requested(self) -> bool:
        return self._pause_req.is_set()

    def hold_at_boundary(self, where: str) -> bool:
        """For a plan that waits between units (a live run's next operation): a pause asked for takes effect
        here, as it would before a unit; False when the operator aborted."""
        if not self._pause_req.is_set():
            return True
        ok = self.wait_for_operator(RunState.PAUSED, f"paused {where}" + (f" ({self._pause_why})" if self._pause_why
                                                                         else ""))
        self._pause_why = ""
        return ok

    def note(self, message: str) -> None:
        """What the run is doing now, in its state (no change of state)."""
        if message != self.message:
            self.message = message
            self.host.ask_publish()

    def abort_requested(self) -> bool:
        """For a plan that waits between units (a live script's next operation): has the operator aborted?"""
        if self.host.stopping():
            raise Interrupted
        return self._abort_req.is_set()

    def bench_sleep(self, seconds: float) -> None:
        """Wait `seconds` of bench time; an abort ends it (Aborted). (Service.sleep is another thing: wall
        seconds that an e-stop ends with EStopped.)"""
        if not self.clock.sleep(seconds, self._wake):
            if self.host.stopping():
                raise Interrupted
            raise Aborted

    def records(self) -> list[Document]:
        return self.log.read()

    # ----------------------------------------------------------------- the run
    def execute(self, resume: bool, hold: str | None = None) -> str:
        """Run the plan to its end; returns the final state (done, aborted or failed), or raises Interrupted.
        `hold`: a run restored after its service's restart waits for the operator first, saying this. While it
        runs, the engine holds the dead-man lease: if this process dies or loses the router, every actuator
        halts and latches."""
        session = self.host.session
        assert session is not None, "the run service is not on the bus"
        if resume:
            start = next((r for r in self.log.read() if r.get("kind") == "start"), None)
            if start is None:
                raise BadInput(f"{self.log.path}: not a run log (no start record)", field="resume")
            self.plan.check_log(start)
            self.run_id = str(start.get("run_id") or self.log.path.stem)
        lease = LeaseHolder(session, self.host.keys, self.name, self.run_id, self.config.zenoh.deadman_s)
        faults = session.declare_subscriber(self.host.keys.all_events, self._on_event)
        try:
            return self._execute(resume, hold)
        finally:
            faults.undeclare()
            lease.release()

    def _on_event(self, sample: Any) -> None:
        """A device's fault that stops runs (the camera: the carriage is not where the gantry says) pauses
        this one at the next unit boundary, saying why."""
        try:
            got = received(sample.key_expr, sample.payload.to_bytes(), m.Event, str(sample.encoding))
        except RainbotError:
            return
        if got is None:
            return
        who, ev = got
        if ev.kind == "fault" and ev.data.get("stops_run") is True and not self._pause_req.is_set():
            self.request_pause(f"{who.service}: {ev.data.get('message', 'a fault')}")

    def _execute(self, resume: bool, hold: str | None) -> str:
        if not resume:
            self.record({"kind": "start", "plan": self.plan.name, "run_id": self.run_id, **self.plan.header()})
        records = self.log.read()
        done = {r["unit"] for r in records if r.get("kind") == "done"}
        open_units = {r["unit"] for r in records if "unit" in r and r["unit"] not in done}
        self.plan.resume(records)
        if resume:
            self.say(f"resuming {self.plan.name!r}: {len(done)} of {self.plan.size()} done"
                     + (f", {', '.join(sorted(open_units))} interrupted" if open_units else ""))
        try:
            if hold is not None and not self.wait_for_operator(RunState.WAITING, hold):
                return self._finish(RunState.ABORTED)
            if not self._until_ready(min(open_units, default="start") if resume else "start", fresh=not resume):
                return self._finish(RunState.ABORTED)
            if resume:
                self.plan.recovered(self.log.read())
            if not self._preflight():
                return self._finish(RunState.ABORTED)
        except RainbotError as exc:  # unattended, and it could not start
            return self._finish(RunState.FAILED, str(exc))
        self._set(RunState.RUNNING, "under way")
        units = self.plan.units()
        index = 0
        while True:
            try:  # an adaptive plan decides its next unit here, and may wait (a script's next operation)
                unit = next(units)
            except StopIteration:
                return self._finish(RunState.DONE)
            except Aborted:
                return self._finish(RunState.ABORTED)
            except RainbotError as exc:  # a plan that could not go on (a live run's recovery failed)
                return self._finish(RunState.FAILED, str(exc))
            index += 1
            self.index, self.kind = index, unit.kind
            if unit.key in done:
                continue
            if self._abort_req.is_set():
                return self._finish(RunState.ABORTED)
            if self._pause_req.is_set() and not self.wait_for_operator(
                    RunState.PAUSED, f"paused before {unit.key}" + (f" ({self._pause_why})" if self._pause_why
                                                                    else "")):
                return self._finish(RunState.ABORTED)
            self._pause_why = ""
            try:
                if not self._run_unit(unit):
                    return self._finish(RunState.ABORTED)
            except RainbotError as exc:  # unattended: the run ends here, its log resumable
                return self._finish(RunState.FAILED, str(exc))
            self.record({"kind": "done", "unit": unit.key})

    def _preflight(self) -> bool:
        """The plan's check before the first unit (the tracked deck against what the bench can see): while it
        finds a problem, the run waits for the operator; False when aborted."""
        while self.preflight is not None and (problem := self.preflight()) is not None:
            if not self.wait_on_failure:
                raise RainbotError(problem, code="preflight")
            if not self.wait_for_operator(RunState.WAITING, "before the first step", problem):
                return False
        return True

    def _until_ready(self, key: str, fresh: bool) -> bool:
        """Ready for the first unit: a fresh run homes and clears what an earlier one left on the cone; a resumed
        one recovers (nothing latched, homed, the cone cleared and booked). While that fails the run waits for
        the operator (unattended: raises); False when aborted."""
        while True:
            try:
                if fresh:
                    self.lab.gantry.home()
                    self._clear_cone(key, only_if_held=True)  # what a crashed earlier run left on the cone
                else:
                    self.recover(key)
                return True
            except RainbotError as exc:
                if self.host.stopping():
                    raise Interrupted from exc
                if not self.wait_on_failure:
                    raise
                if not self.wait_for_operator(RunState.WAITING, f"could not get ready for {key}", str(exc)):
                    return False
                fresh = False

    def _run_unit(self, unit: Unit) -> bool:
        """Run one unit until it completes (True) or the operator aborts (False)."""
        while True:
            self._set(RunState.RUNNING, f"{unit.key}: {unit.kind}")
            self.emit_doc({"kind": "unit", "unit": unit.key, "unit_kind": unit.kind, "index": self.index,
                           "of": self.plan.size(), "elapsed_s": time.monotonic() - self._t0})
            try:
                unit.run()
                return True
            except Aborted:
                return False
            except RainbotError as exc:
                if self.host.stopping():  # the devices went away because everything is stopping
                    raise Interrupted from exc
                why = "e-stop" if isinstance(exc, EStopped) else "device error" if exc.kind != "refused" else \
                    "a check"
                self.record({"kind": "failed", "unit": unit.key, "error": str(exc)})
                if not self.wait_on_failure:
                    raise
                while True:
                    if not self.wait_for_operator(RunState.WAITING, f"{unit.key} ({unit.kind}) stopped by {why}",
                                                  str(exc)):
                        return False
                    try:
                        self.recover(unit.key)
                        break
                    except RainbotError as exc2:
                        exc = exc2
                self.plan.recovered(self.log.read())  # what the unit already did is not redone

    def recover(self, key: str) -> None:
        """Before continuing after a stop: nothing e-stopped, gantry homed, no tip on the cone."""
        stopped = self.lab.latched()
        if stopped:
            raise EStopped(f"still e-stopped: {', '.join(stopped)} (rainbot-svc reset {' '.join(stopped)})")
        self.lab.gantry.home()
        self._clear_cone(key)

    def _clear_cone(self, key: str, only_if_held: bool = False) -> None:
        """A tip (or a pressed plunger) left on the cone goes to the waste, what it held booked there, and the
        log says so (`only_if_held`: only when there was something; a fresh run's start, where a campaign's
        cell begins again after a crash with the tip it held)."""
        cleared = clear_cone(self.lab)  # books what the tip held into the waste
        if cleared is None and only_if_held:
            return
        if cleared is not None:
            self.say(f"  recovery: tip cleared into the waste ({cleared.ul:g} uL discarded)")
        self.record({"kind": "recovered", "unit": key, "discarded_ul": cleared.ul if cleared else 0.0,
                     "source": cleared.source if cleared else ""})

    def _finish(self, state: RunState, error: str | None = None) -> str:
        elapsed = time.monotonic() - self._t0
        self.record({"kind": "finished", "state": str(state), **({"error": error} if error else {})})
        self._set(state, f"{state} after {elapsed:.0f} s", error)
        done = sum(1 for r in self.log.read() if r.get("kind") == "done")
        self.emit_doc({"kind": "summary", "state": str(state), "done": done, "of": self.plan.size(),
                       "elapsed_s": elapsed, "log": str(self.log.path), "plan": self.plan.name, "error": error})
        return str(state)


def operator_text(doc: Document, cell: str | None = None) -> str:
    """What a run waiting for a person asks of them (an `operator` document); `cell`: which of a fleet's."""
    who = f"{cell}: " if cell else ""
    return (f"\n  {who}[{doc['state']}] {doc['message']}" + (f"\n  error: {doc['error']}" if doc["error"] else "")
            + f"\n  (rainbot-svc run-ctl resume | abort{f' -c <{cell} config>' if cell else ''})")


class Terminal:
    """The terminal's view of a run (a subscriber): a progress bar redrawn in place on a tty, and the
    plan's own lines; everything line by line when the output is a file."""

    def __init__(self, out: Any = None) -> None:
        self.out = out or sys.stdout

    def __call__(self, doc: Document) -> None:
        kind = doc.get("kind")
        if kind == "unit":
            width, i, n = 30, doc["index"], max(1, doc["of"])
            filled = int(width * (i - 1) / n)
            self._line(f"[{'#' * filled}{'.' * (width - filled)}] {i}/{doc['of']} {doc['unit_kind']}  "
                       f"({doc['elapsed_s']:.0f} s)", progress=True)
        elif kind == "say":
            self._line(doc["text"])
        elif kind == "operator":
            self._line(operator_text(doc))
        elif kind == "summary":
            self._line(f"\n{doc['plan']}: {doc['state']}; {doc['done']} of {doc['of']} units done in "
                       f"{doc['elapsed_s']:.0f} s; log {doc['log']}")

    def _line(self, text: str, progress: bool = False) -> None:
        tty = self.out.isatty()
        if tty and progress:
            print("\r" + text.ljust(100)[:100], end="", flush=True, file=self.out)
            return
        if tty:
            print("\r" + " " * 100 + "\r", end="", file=self.out)
        print(text, flush=True, file=self.out)

