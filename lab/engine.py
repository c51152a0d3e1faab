"""One procedure engine: a protocol run and a CEID campaign run on it alike (as Bluesky's RunEngine runs
any plan).

A plan is a source of units of bench work (a protocol step; a campaign's references, its target, one
experiment), each named by a key in the run log. The engine, a bus service (`run`: pause, resume,
abort), runs them one at a time:

    starting -> running -> paused | waiting -> resuming -> running ... -> done | aborted

- `pause` and `abort` take effect at the next unit boundary (`abort` at once while paused or waiting).
- A unit that fails (an error reply, a timeout, a lost service, an e-stop) puts the run in `waiting`
  with the error. Only an operator's `resume` continues it, after recovery (nothing latched, the gantry
  homed, a tip left on the cone emptied into the waste and booked), and the unit runs again; what its
  log records say it already did is not done twice. Unattended (`wait_on_failure=False`, the demo) the
  run stops there instead, its log resumable.
- Every record is appended to the fsynced run log before the engine goes on; a run resumed from its log
  skips the units the log records as done.
- What is shown (the terminal's progress, a protocol's RYB verdict) subscribes to the documents the
  engine emits (`subscribe`); none of it is engine code, and a subscriber that fails is logged and
  counted (`subscriber_errors` in the state), never the run's end. The twin reads the bus, not these.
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
from ..shared.service import Context, NoArgs, Service, command
from .transfer import clear_cone

log = logging.getLogger("rainbot.engine")

Document = dict[str, Any]
Subscriber = Callable[[Document], None]
LIVE = ("starting", "running", "paused", "waiting", "resuming")  # the run states of a run still going
FINISHED = ("done", "aborted")
HELD = ("paused", "waiting")  # the states a run waits in for a person


class DeckChange(m.Args):
    """What a person did to the deck while the run waited: full tip racks put back (`rack`: that one only)."""

    action: Literal["refill-tips"]
    rack: str | None = None


class Aborted(Exception):
    """The operator aborted while a unit was waiting (a wait or a pause step)."""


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


class Engine(Service):
    name = "run"
    actuator = False

    def __init__(self, config: BenchConfig, lab: Any, plan: Plan, log_path: str | Path,
                 wait_on_failure: bool = True) -> None:
        super().__init__(config, getattr(lab, "clock", None))  # the run's time is its lab's
        self.lab, self.plan = lab, plan
        self.log = JsonLog(Path(log_path))
        self.wait_on_failure = wait_on_failure
        self.run_state = "starting"
        self.index = 0  # 1-based position of the unit in hand
        self.kind: str | None = None
        self.message = ""
        self.error: str | None = None
        self._subscribers: list[Subscriber] = []
        self.subscriber_errors = 0  # documents a subscriber failed on (each logged with its traceback)
        self._go = threading.Event()
        self._pause_req = threading.Event()
        self._abort_req = threading.Event()
        self._pause_why = ""  # who asked for the pause, when a device's fault did
        self._held = threading.Lock()  # a deck change and a resume: one, then the other
        self._t0 = time.monotonic()
        # Names this run's records everywhere (the twin's log files); a resumed run keeps its first id.
        self.run_id = f"{file_part(plan.name, 40)}-{file_stamp()}"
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

    # ----------------------------------------------------------------- bus side
    def state_data(self) -> dict[str, Any]:
        n = max(1, self.plan.size())  # an adaptive plan's size is an estimate: progress stops at 1
        done = min(n, self.index - 1 if self.run_state != "done" else n)
        return {"plan": self.plan.name, "state": self.run_state, "step": self.index, "steps": self.plan.size(),
                "kind": self.kind, "progress": round(done / n, 4),
                "paused": self.run_state == "paused", "waiting_for_operator": self.run_state == "waiting",
                "pause_requested": self._pause_req.is_set(), "abort_requested": self._abort_req.is_set(),
                "message": self.message, "error": self.error, "log": str(self.log.path),
                "run_id": self.run_id, "subscriber_errors": self.subscriber_errors}

    def halt(self) -> None:
        """The devices stop themselves; the unit in hand fails and the run waits for an operator."""

    @command("pause", NoArgs, motion=False)
    def pause(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """Pause at the next unit boundary."""
        if self.run_state in FINISHED:
            raise Refused(f"the run is {self.run_state}", code="finished")
        self._pause_req.set()
        ctx.emit("operator", action="pause")
        return self.state_data()

    @command("resume", NoArgs, motion=False)
    def resume(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """Continue a paused run, or one waiting for the operator."""
        if self.run_state not in HELD and not self._pause_req.is_set():
            raise Refused(f"nothing to resume: the run is {self.run_state}", code="not_paused")
        latched = self.lab.latched()
        if latched:
            raise Refused(f"{', '.join(latched)} still latched by the e-stop: reset first (rainbot-svc reset all), "
                          "then resume", code="latched")
        ctx.emit("operator", action="resume")
        return self._release(self._pause_req.clear)

    @command("abort", NoArgs, motion=False)
    def abort(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """Stop at the next unit boundary (at once, if paused or waiting); the log stays resumable."""
        if self.run_state in FINISHED:
            raise Refused(f"the run is {self.run_state}", code="finished")
        ctx.emit("operator", action="abort")
        return self._release(self._abort_req.set)

    @command("deck", DeckChange, motion=False)
    def deck(self, args: DeckChange, ctx: Context) -> dict[str, Any]:
        """The run owns the deck it tracks: a change made while it is paused or waiting is applied to that deck
        (saved, and on the bus) and written to the run log with the deck as it now is, so a resumed run keeps it."""
        with self._held:
            if self.run_state not in HELD:
                raise Refused(f"the run is {self.run_state}: pause it first (rainbot-svc run-ctl pause), change the "
                              "deck, then resume", code="not_paused")
            deck = self.lab.deck
            freed = deck.refill_tips(args.rack)
            self.record({"kind": "deck", "action": args.action, "rack": args.rack, "freed": freed,
                         "deck": deck.snapshot()})
        ctx.emit("deck", action=args.action, rack=args.rack, freed=freed)
        return {"freed": freed, "tips_left": deck.tips_left()}

    def _release(self, before_go: Callable[[], None]) -> dict[str, Any]:
        """Wake a waiting run; answer with the state it moved to (the run loop looks every 0.2 s)."""
        held = self.run_state
        with self._held:
            before_go()
            self._go.set()
        deadline = time.monotonic() + 2.0
        while self.run_state == held and held in HELD and time.monotonic() < deadline:
            time.sleep(0.02)
        return self.state_data()

    def _set(self, state: str, message: str = "", error: str | None = None) -> None:
        self.run_state, self.message, self.error = state, message, error
        self.publish_state()

    # ----------------------------------------------------------------- what plans call
    def wait_for_operator(self, state: str, message: str, error: str | None = None) -> bool:
        """Block until resume (True) or abort (False)."""
        self._go.clear()
        self._set(state, message, error)
        self.emit_doc({"kind": "operator", "state": state, "message": message, "error": error})
        while not self._go.wait(0.2):
            if self._stop.is_set():  # the process is stopping (SIGTERM): the log stays resumable
                return False
        if self._abort_req.is_set():
            return False
        self._set("resuming", f"resumed: {message}")
        return True

    def pause_here(self, message: str) -> None:
        """A plan's own pause (a protocol's pause step): wait for the operator, or raise Aborted."""
        if not self.wait_for_operator("waiting", message):
            raise Aborted

    def request_abort(self) -> None:
        """Stop at the next unit boundary (a coordinator's say: a fleet campaign giving up a cell)."""
        self._abort_req.set()
        self._go.set()

    def abort_requested(self) -> bool:
        """For a plan that waits between units (an approval): has the operator aborted?"""
        return self._abort_req.is_set() or self._stop.is_set()

    def bench_sleep(self, seconds: float) -> None:
        """Wait `seconds` of bench time; an abort ends it (Aborted). (Service.sleep is another thing: wall
        seconds that an e-stop ends with EStopped.)"""
        if not self.clock.sleep(seconds, self._abort_req):
            raise Aborted

    def records(self) -> list[Document]:
        return self.log.read()

    # ----------------------------------------------------------------- the run
    def execute(self, resume: bool) -> str:
        """Run the plan to its end; returns the final state (done or aborted). While it runs, the engine holds
        the dead-man lease: if this process dies or loses the router, every actuator halts and latches."""
        assert self.session is not None, "start() the engine first"
        if resume:
            start = next((r for r in self.log.read() if r.get("kind") == "start"), None)
            if start is None:
                raise BadInput(f"{self.log.path}: not a run log (no start record)", field="resume")
            self.plan.check_log(start)
            self.run_id = str(start.get("run_id") or self.log.path.stem)
        lease = LeaseHolder(self.session, self.keys, self.name, self.run_id, self.config.zenoh.deadman_s)
        faults = self.session.declare_subscriber(self.keys.all_events, self._on_event)
        try:
            return self._execute(resume)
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
            self._pause_why = f"{who.service}: {ev.data.get('message', 'a fault')}"
            self._pause_req.set()
            self.emit_doc({"kind": "say", "text": f"  pausing at the next step: {self._pause_why}"})
            self.ask_publish()

    def _execute(self, resume: bool) -> str:
        if not resume:
            self.record({"kind": "start", "plan": self.plan.name, "run_id": self.run_id, **self.plan.header()})
        records = self.log.read()
        done = {r["unit"] for r in records if r.get("kind") == "done"}
        open_units = {r["unit"] for r in records if "unit" in r and r["unit"] not in done}
        self.plan.resume(records)
        if resume:
            self.say(f"resuming {self.plan.name!r}: {len(done)} of {self.plan.size()} done"
                     + (f", {', '.join(sorted(open_units))} interrupted" if open_units else ""))
        if resume:  # nothing latched, homed, and whatever the stop left on the cone goes to the waste first
            self._recover(min(open_units, default="start"))
            self.plan.recovered(self.log.read())
        else:
            self.lab.gantry.home()
            self._clear_cone("start", only_if_held=True)  # what a crashed earlier run left on the cone
        units = self.plan.units()
        index = 0
        while True:
            try:  # an adaptive plan decides its next unit here, and may wait (an operator's approval)
                unit = next(units)
            except StopIteration:
                return self._finish("done")
            except Aborted:
                return self._finish("aborted")
            index += 1
            self.index, self.kind = index, unit.kind
            if unit.key in done:
                continue
            if self._abort_req.is_set():
                return self._finish("aborted")
            if self._pause_req.is_set() and not self.wait_for_operator(
                    "paused", f"paused before {unit.key}" + (f" ({self._pause_why})" if self._pause_why else "")):
                return self._finish("aborted")
            self._pause_why = ""
            if not self._run_unit(unit):
                return self._finish("aborted")
            self.record({"kind": "done", "unit": unit.key})

    def _run_unit(self, unit: Unit) -> bool:
        """Run one unit until it completes (True) or the operator aborts (False)."""
        while True:
            self._set("running", f"{unit.key}: {unit.kind}")
            self.emit_doc({"kind": "unit", "unit": unit.key, "unit_kind": unit.kind, "index": self.index,
                           "of": self.plan.size(), "elapsed_s": time.monotonic() - self._t0})
            try:
                unit.run()
                return True
            except Aborted:
                return False
            except RainbotError as exc:
                why = "e-stop" if isinstance(exc, EStopped) else "device error"
                self.record({"kind": "failed", "unit": unit.key, "error": str(exc)})
                if not self.wait_on_failure:
                    raise
                while True:
                    if not self.wait_for_operator("waiting", f"{unit.key} ({unit.kind}) stopped by {why}", str(exc)):
                        return False
                    try:
                        self._recover(unit.key)
                        break
                    except RainbotError as exc2:
                        exc = exc2
                self.plan.recovered(self.log.read())  # what the unit already did is not redone

    def _recover(self, key: str) -> None:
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

    def _finish(self, state: str) -> str:
        elapsed = time.monotonic() - self._t0
        self.record({"kind": "finished", "state": state})
        self._set(state, f"{state} after {elapsed:.0f} s")
        done = sum(1 for r in self.log.read() if r.get("kind") == "done")
        self.emit_doc({"kind": "summary", "state": state, "done": done, "of": self.plan.size(),
                       "elapsed_s": elapsed, "log": str(self.log.path), "plan": self.plan.name})
        return state


def run_plan(config: BenchConfig, lab: Any, plan: Plan, log_path: str | Path, resume: bool,
             subscribers: tuple[Subscriber, ...] = (), wait_on_failure: bool = True) -> str:
    """The engine on the bus for one plan: started, run, stopped."""
    engine = Engine(config, lab, plan, log_path, wait_on_failure=wait_on_failure)
    for fn in subscribers:
        engine.subscribe(fn)
    try:
        engine.start()
        return engine.execute(resume)
    finally:
        engine.stop()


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

