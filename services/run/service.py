"""`rainbot-svc run-service`: the cell's runs and its deck, on the bench's side (as Bluesky's queue server holds
the plan queue and the run engine on the instrument's side: clients submit, watch and control).

- A queue of runs (store.py): `submit` (a protocol, its steps whole) and `open` (a live run: a client's operations
  one at a time, live.py), `queue`, `item`, `history`, `remove`, `move`, `clear`, `hold`, `start`; one run at a
  time is current, on the procedure engine (lab/engine.py) with its dead-man lease and its run log here.
- `pause`, `resume`, `abort` act on the current run; a run ends when its plan does, never with the process that
  submitted it. Stopped (SIGTERM) or killed mid-run, the service holds that run again when it next starts,
  waiting for the operator.
- The deck (deckowner.py): this service is its one writer. `deck` shows it, takes a person's refill of the tip racks
  (while no run is live, or while the live one is held: that run books it) and a reset (every rack full, every
  well as the deck file says: refused while a run is live; it ends any run that could still be resumed), and
  reads the deck file again. Each change is a `deck` event, which the simulated bench plays as the person would.
- Before a run's first unit, the tracked deck is checked against what the bench knows of itself (world.py) and,
  for a protocol, dry-run on the deck as it is then; a problem holds the run, saying what.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from pathlib import Path
from typing import Any, ClassVar, Literal

import zenoh
from pydantic import Field

from ...lab import Lab
from ...lab.engine import DeckChange, Engine, Interrupted
from ...lab.plans.protocol import plan as dry
from ...lab.plans.protocol.protocol import Protocol, parse_protocol
from ...lab.plans.protocol.runner import ProtocolPlan, RybVerdict, check_digest, ryb_check
from ...lab.states import FINISHED, LIVE, RunState
from ...shared import messages as m
from ...shared.config import BenchConfig
from ...shared.errors import BadInput, RainbotError, Refused, error_for
from ...shared.jsonlog import JsonLog, file_part, file_stamp
from ...shared.keys import NAME_PATTERN
from ...shared.service import Context, NoArgs, Service, command
from .config import RunConfig
from .deckowner import DeckOwner
from .live import LivePlan
from .ops import parse_op
from .store import Item, Store
from .world import disagreement, simulated_truth

log = logging.getLogger("rainbot.run")

STOP_WAIT_S = 20.0  # how long a stopping service waits for its run to reach a boundary it can be left at
OP_WAIT_MAX_S = 10.0
CLIENT_SEEN_S = 3.0  # how long `open` looks for its client's token


class Submit(m.Args):
    protocol: dict[str, Any]  # the protocol's steps (its file, validated by the submitter and again here)
    digest: str = Field(min_length=1, max_length=64)
    source: str = Field("", max_length=1000)
    log: str | None = Field(None, max_length=1000, description="the run log's path on this host (absolute, .jsonl)")
    resume: str | None = Field(None, max_length=1000, description="a run to continue: its item, run id or log")
    at: int | None = Field(None, ge=0, description="its place in the queue (default: last)")


class Open(m.Args):
    name: str = Field(min_length=1, max_length=200)
    client: str = Field(pattern=NAME_PATTERN, description="the client's liveliness token (Keys.run_client)")
    wait_on_failure: bool = False  # attended: a failed operation waits for the operator, then runs again
    at: int | None = Field(None, ge=0)
    touches: list[str] | None = Field(None, max_length=1000, description="the wells (or labware) it will draw "
                                      "from or fill, checked against the bench before it starts (none: every well)")


class OpArgs(m.Args):
    item: str = Field(min_length=1, max_length=64)
    seq: int = Field(ge=1)
    op: dict[str, Any]
    wait_s: float = Field(5.0, ge=0, le=OP_WAIT_MAX_S, description="how long to wait for it to finish")


class ItemRef(m.Args):
    item: str = Field(min_length=1, max_length=1000)


class Move(m.Args):
    item: str = Field(min_length=1, max_length=64)
    to: int = Field(ge=0)


class Start(m.Args):
    item: str | None = Field(None, min_length=1, max_length=64)


class Clear(m.Args):
    what: Literal["queue", "history"] = "queue"


class History(m.Args):
    limit: int = Field(20, ge=1, le=1000)


class DeckVerb(m.Args):
    action: Literal["show", "refill-tips", "reset", "reload"] = "show"
    rack: str | None = Field(None, min_length=1, max_length=64)


IDLE = {"plan": None, "state": str(RunState.IDLE), "step": 0, "steps": 0, "kind": None, "progress": 0.0,
        "paused": False, "waiting_for_operator": False, "pause_requested": False, "abort_requested": False,
        "message": "", "error": None, "log": None, "run_id": None, "subscriber_errors": 0}


class RunService(Service):
    name = "run"
    actuator = False
    immediate_workers: ClassVar[int] = 8  # long polls of live runs' operations beside every other verb

    def __init__(self, config: BenchConfig) -> None:
        super().__init__(config)
        self.rc = RunConfig.of(config)
        self.folder = config.path(self.rc.runs_dir)
        self.store = Store(self.folder, self.rc.history)
        self.store.load()  # a queue file that does not read is refused here, before anything starts
        self.owner = DeckOwner(config)
        self.lab: Lab | None = None
        self.engine: Engine | None = None
        self.item: Item | None = None
        self.plan: Any = None
        self.clients: set[str] = set()
        self._runner: threading.Thread | None = None
        self._stopping = threading.Event()

    # ----------------------------------------------------------------- the engine's host
    def stopping(self) -> bool:
        return self._stopping.is_set()

    # ----------------------------------------------------------------- lifecycle
    def on_bus(self, s: zenoh.Session) -> None:
        self.lab = Lab(self.config, s, own_session=False, deck_owner=self.owner)
        self._declared.extend(self.owner.declare(s))
        self._declared.append(s.liveliness().declare_subscriber(self.keys.all_run_clients, self._on_client,
                                                                history=True))
        self._runner = threading.Thread(target=self._run_loop, name="run-runner", daemon=True)
        self._runner.start()

    def start(self) -> None:
        super().start()
        self.owner.publish()

    def stop(self) -> None:
        """The run in hand is left where it stands (its log open): held again at the next start."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        with self.store.changed:
            self.store.changed.notify_all()
        if self.engine is not None:
            self.engine.interrupt()
        if isinstance(self.plan, LivePlan):
            self.plan.fail_pending("the run service is stopping")
        if self._runner is not None:
            self._runner.join(STOP_WAIT_S)
        super().stop()

    def _on_client(self, sample: zenoh.Sample) -> None:
        client = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.DELETE:
            self.clients.discard(client)
            item = self.item
            if item is not None and item.client == client and self.engine is not None and self.engine.live:
                self.engine.request_pause(f"its client {client} went silent (the process that drove it died, or "
                                          "lost the bus)")
        else:
            self.clients.add(client)

    def state_data(self) -> dict[str, Any]:
        engine = self.engine
        data = dict(engine.state_data()) if engine is not None else dict(IDLE)
        with self.store.lock:
            last = self.store.history[0].brief() if self.store.history else None
            data.update(item=self.item.item if self.item else None,
                        queue=[i.brief() for i in self.store.queue], held=self.store.held, last=last)
        data["tips_left"] = self.owner.deck.tips_left()
        return data

    # ----------------------------------------------------------------- the runs, one at a time
    def _run_loop(self) -> None:
        with self.store.lock:
            restored = self.store.current
        if restored is not None:
            self._execute(restored, restored=True)
        while not self._stopping.is_set():
            with self.store.changed:
                item = self.store.take()
                if item is None:
                    self.store.changed.wait(0.5)
                    continue
            self._execute(item)

    def _plan(self, item: Item) -> Any:
        assert self.lab is not None
        if item.kind == "protocol":
            proto = Protocol.model_validate(item.protocol)
            return ProtocolPlan(self.config, self.lab, proto, item.digest or "")
        return LivePlan(item.name, self.lab, lambda: item.client in self.clients)

    def _execute(self, item: Item, restored: bool = False) -> None:
        hold = None
        if restored:
            if item.kind == "live":  # its client's operations cannot be asked again: it ends, the cone cleared next
                self._finished(item, "aborted", note="the run service restarted while this live run was in hand; "
                               "the operations it sent are done (the next run clears the cone first)")
                return
            hold = ("the run service restarted while this run was in hand: reset what is latched (rainbot-svc "
                    "reset all), then resume it (rainbot-svc run-ctl resume), or abort it")
        resume = item.resume or restored
        try:
            plan = self._plan(item)
            engine = Engine(self, self.lab, plan, item.log, wait_on_failure=item.wait_on_failure,
                            run_id=item.run_id, preflight=lambda: self._preflight(plan, resume))
        except RainbotError as exc:
            self._finished(item, "failed", error=str(exc))
            return
        engine.subscribe(self._publisher(item, engine))
        if isinstance(plan, ProtocolPlan):
            engine.subscribe(RybVerdict(plan.proto.ryb_tolerance_pp, say=engine.say))
        with self.store.lock:
            self.item, self.plan, self.engine = item, plan, engine
            if self.store.current is not None:
                self.store.current = self.store.current.model_copy(update={"run_id": engine.run_id})
                self.store.save()
        self.publish_state()
        error = None
        try:
            state = engine.execute(resume=resume, hold=hold)
            error = engine.error if state == RunState.FAILED else None
        except Interrupted:
            log.warning("run %s left as it stands: the service is stopping (held again at its next start)",
                        engine.run_id)
            return
        except RainbotError as exc:
            state, error = str(RunState.FAILED), str(exc)
        except Exception as exc:  # a bug must not leave the queue stuck with a run nobody holds
            log.exception("run %s failed", engine.run_id)
            state, error = str(RunState.FAILED), f"{type(exc).__name__}: {exc}"
        finally:
            if isinstance(plan, LivePlan):
                plan.fail_pending(f"the run has ended ({engine.state}" + (f": {engine.error}" if engine.error else "")
                                  + ")", code="aborted" if engine.state == RunState.ABORTED else "run_ended")
        check = ryb_check(item.log, plan.proto.ryb_tolerance_pp) if isinstance(plan, ProtocolPlan) else None
        self._finished(item, state, error=error, run_id=engine.run_id,
                       ryb=dataclasses.asdict(check) if check is not None else None,
                       resumable=item.kind == "protocol" and state != RunState.DONE,
                       note=getattr(plan, "ended_why", ""))

    def _finished(self, item: Item, state: str, **update: Any) -> None:
        with self.store.lock:
            if self.store.current is None or self.store.current.item != item.item:
                self.store.current = item
            self.store.finish(state, **{k: v for k, v in update.items() if v is not None})
            self.engine, self.item, self.plan = None, None, None
        self.publish_state()

    def _preflight(self, plan: Any, resume: bool) -> str | None:
        """Before the first unit: the tracked deck against the simulated world; a fresh protocol dry-run on the
        deck as it is now (it may have waited in the queue behind other runs)."""
        assert self.lab is not None
        truth = simulated_truth(self.lab)
        wells = plan.wells() if isinstance(plan, ProtocolPlan) else (None if self.item is None or
                                                                     self.item.touches is None
                                                                     else set(self.item.touches))
        if truth is not None and (problem := disagreement(self.owner.deck, truth, self.rc.world_tolerance, wells)):
            return problem
        if isinstance(plan, ProtocolPlan) and not resume:
            found = dry.dry_run(plan.proto, self.owner.deck, self.config)
            if found.problems:
                return ("the protocol cannot run on the deck as it is now: " + "; ".join(found.problems[:5])
                        + ("; ..." if len(found.problems) > 5 else "") + " (change the deck, then resume; or abort)")
        return None

    def _publisher(self, item: Item, engine: Engine) -> Any:
        def put(doc: dict[str, Any]) -> None:
            if self.session is not None:
                msg = m.RunDoc(item=item.item, run_id=engine.run_id, doc=doc)
                self.session.put(self.keys.run_doc(), m.encode(msg), encoding=m.MSGPACK)

        return put

    # ----------------------------------------------------------------- the queue's verbs
    def _log_path(self, given: str | None, stem: str, item: str) -> str:
        if given is None:
            return str(self.folder / f"{file_part(stem, 40)}-{file_stamp()}-{item}.jsonl")
        p = Path(given)
        if not p.is_absolute() or p.suffix != ".jsonl":
            raise BadInput(f"log: {given!r} must be an absolute path ending .jsonl (on the run service's host)",
                           field="log")
        if p.exists():
            raise BadInput(f"log: {given} exists: give a new file (or continue that run with --resume)", field="log")
        if any(it.log == str(p) for it in [*self.store.queue, *([self.store.current] if self.store.current else [])]):
            raise BadInput(f"log: {given} is another queued run's", field="log")
        return str(p)

    def _resumed(self, ref: str, digest: str) -> tuple[str, str | None]:
        """The log (and run id) of the run `ref` names, if it may be continued by a protocol of `digest`."""
        found = self.store.find(ref)
        if found is not None:
            if found.state in ("queued", "running"):
                raise Refused(f"resume: {ref} is {found.state}: it needs no resume", code="not_finished",
                              field="resume")
            if not found.resumable:
                why = found.note or f"it is {found.state}"
                raise Refused(f"resume: {ref} cannot be continued ({why})", code="not_resumable", field="resume")
            path = found.log
        else:
            path = ref
        if not Path(path).is_file():
            raise BadInput(f"resume: no run {ref!r} in this service's history, and no log at that path on its host",
                           field="resume")
        start = next((r for r in JsonLog(path).read() if r.get("kind") == "start"), None)
        if start is None:
            raise BadInput(f"resume: {path} is not a run log (no start record)", field="resume")
        check_digest(start, digest)
        return path, start.get("run_id")

    @command("submit", Submit, motion=False)
    def submit(self, args: Submit, ctx: Context) -> dict[str, Any]:
        """Queue a protocol run (its steps whole); or, with `resume`, the continuation of a run that stopped."""
        proto = parse_protocol(args.protocol, "args.protocol")
        if args.resume is not None:
            path, run_id = self._resumed(args.resume, args.digest)
            item = Item(kind="protocol", name=proto.name, log=path, resume=True, protocol=args.protocol,
                        digest=args.digest, source=args.source, run_id=run_id)
        else:
            with self.store.lock:
                idle = self.store.current is None and not self.store.queue
            if idle:  # what cannot run on the deck as it is now is refused before it is queued
                found = dry.dry_run(proto, self.owner.deck, self.config)
                if found.problems:
                    raise Refused(f"{len(found.problems)} problem(s), nothing queued: " + "; ".join(found.problems),
                                  code="dry_run")
            item = Item(kind="protocol", name=proto.name, log="-", protocol=args.protocol, digest=args.digest,
                        source=args.source)
            item = item.model_copy(update={"log": self._log_path(args.log, Path(args.source).stem or proto.name,
                                                                 item.item)})
        pos = self.store.add(item, args.at)
        ctx.emit("queued", item=item.item, name=item.name, position=pos, resume=item.resume)
        self.ask_publish()
        return {"item": item.item, "position": pos, "log": item.log, "run_id": item.run_id}

    @command("open", Open, motion=False)
    def open_live(self, args: Open, ctx: Context) -> dict[str, Any]:
        """Queue a live run: its client sends its operations one at a time (`op`) while its token lives."""
        if not self._client_alive(args.client):
            raise BadInput(f"client: no liveliness token {self.keys.run_client(args.client)}: declare it first (the "
                           "run pauses when it goes)", field="client")
        self.clients.add(args.client)
        touches = None if args.touches is None else sorted(self._refs(args.touches))
        item = Item(kind="live", name=args.name, log="-", client=args.client, wait_on_failure=args.wait_on_failure,
                    touches=touches)
        item = item.model_copy(update={"log": self._log_path(None, f"live-{args.name}", item.item)})
        pos = self.store.add(item, args.at)
        ctx.emit("queued", item=item.item, name=item.name, position=pos, live=True)
        self.ask_publish()
        return {"item": item.item, "position": pos, "log": item.log}

    def _refs(self, names: list[str]) -> set[str]:
        """Wells by name, labware by every well of it (BadInput naming one the deck does not have)."""
        deck, refs = self.owner.deck, set()
        for name in names:
            if name in deck.wells:
                refs |= {w.ref for w in deck.wells[name].values()}
            else:
                try:
                    refs.add(deck.well(name).ref)
                except BadInput as exc:
                    raise BadInput(f"touches: {exc.message}", field="touches") from None
        return refs

    def _client_alive(self, client: str) -> bool:
        """Its token seen by this service's subscriber, or found by asking (the token and the query that names
        it may reach the router in either order: asked again for a moment)."""
        assert self.session is not None
        deadline = time.monotonic() + CLIENT_SEEN_S
        while True:
            if client in self.clients or any(r.ok is not None for r in self.session.liveliness().get(
                    self.keys.run_client(client), timeout=1.0)):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.1)

    def _live(self, item_id: str) -> LivePlan:
        """The current run, if it is the live run `item_id` (else why not, for its client to act on)."""
        plan, item = self.plan, self.item
        if item is not None and item.item == item_id and isinstance(plan, LivePlan):
            return plan
        found = self.store.find(item_id)
        if found is None:
            raise BadInput(f"item: no run {item_id!r}", field="item")
        if found.state == "queued":
            raise Refused(f"{item_id} waits in the queue (position {self.store.queue.index(found) + 1}): it has not "
                          "started", code="queued")
        if found.kind != "live":
            raise BadInput(f"item: {item_id} is a protocol run: it takes no operations", field="item")
        raise Refused(f"the run has ended ({found.state}" + (f": {found.note or found.error}" if found.note or
                                                             found.error else "") + ")", code="run_ended")

    @command("op", OpArgs, motion=False)
    def op(self, args: OpArgs, ctx: Context) -> dict[str, Any]:
        """One operation of a live run: checked whole (refused: nothing moved, the run goes on), then run as its
        next unit. Asked again with the same `seq`, it is not queued twice: the answer says whether it is done."""
        plan = self._live(args.item)
        plan.submit(args.seq, parse_op(args.op))
        outcome = plan.wait(args.seq, args.wait_s)
        if outcome is None:
            engine = self.engine
            return {"done": False, "state": str(engine.state) if engine else "idle",
                    "message": engine.message if engine else ""}
        ok, payload = outcome
        if not ok:
            raise error_for(payload["kind"], payload["code"], payload["message"], payload.get("field"))
        return {"done": True, "result": {k: v for k, v in payload.items() if k != "deck"},
                "deck": payload.get("deck")}

    @command("close", ItemRef, motion=False)
    def close_live(self, args: ItemRef, ctx: Context) -> dict[str, Any]:
        """A live run's client is done: the run ends once what it asked for is done (a queued one is removed)."""
        with self.store.lock:
            queued = any(i.item == args.item for i in self.store.queue)
        if queued:
            return {"item": self.store.remove(args.item, "its client closed it before it started").brief()}
        try:
            self._live(args.item).close()
        except Refused as exc:
            if exc.code != "run_ended":
                raise
        return {"item": args.item, "closing": True}

    @command("queue", NoArgs, motion=False)
    def list_queue(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """The run in hand, the queue in order, whether it is held, and the last runs that ended."""
        with self.store.lock:
            return {**self.store.brief(), "history": [i.brief() for i in self.store.history[:10]],
                    "run": self.state_data()}

    @command("item", ItemRef, motion=False)
    def one_item(self, args: ItemRef, ctx: Context) -> dict[str, Any]:
        """One run, queued, in hand or ended (by its item, run id or log), with how it ended."""
        found = self.store.find(args.item)
        if found is None:
            raise BadInput(f"item: no run {args.item!r}", field="item")
        return found.model_dump(mode="json", exclude={"protocol"})

    @command("history", History, motion=False)
    def history(self, args: History, ctx: Context) -> dict[str, Any]:
        """The runs that ended, newest first."""
        with self.store.lock:
            return {"history": [i.brief() for i in self.store.history[: args.limit]]}

    @command("remove", ItemRef, motion=False)
    def remove(self, args: ItemRef, ctx: Context) -> dict[str, Any]:
        """Take a queued run out of the queue (to the history, as removed)."""
        done = self.store.remove(args.item)
        ctx.emit("removed", item=args.item)
        self.ask_publish()
        return {"item": done.brief()}

    @command("move", Move, motion=False)
    def move(self, args: Move, ctx: Context) -> dict[str, Any]:
        """Move a queued run to another place in the queue (0: next)."""
        pos = self.store.move(args.item, args.to)
        self.ask_publish()
        return {"item": args.item, "position": pos}

    @command("clear", Clear, motion=False)
    def clear(self, args: Clear, ctx: Context) -> dict[str, Any]:
        """Empty the queue (its runs to the history, as removed), or forget the history (the logs stay)."""
        if args.what == "history":
            with self.store.lock:
                n = len(self.store.history)
                self.store.history.clear()
                self.store.save()
        else:
            n = self.store.clear()
        ctx.emit("cleared", what=args.what, n=n)
        self.ask_publish()
        return {"cleared": n, "what": args.what}

    @command("hold", NoArgs, motion=False)
    def hold(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """Start no further run from the queue (the one in hand goes on) until `start`."""
        with self.store.lock:
            self.store.held = True
            self.store.save()
        ctx.emit("operator", action="hold")
        self.ask_publish()
        return self.store.brief()

    @command("start", Start, motion=False)
    def start_queue(self, args: Start, ctx: Context) -> dict[str, Any]:
        """Let the queue run again (`item`: that queued run next)."""
        with self.store.lock:
            if args.item is not None:
                self.store.move(args.item, 0)
            self.store.held = False
            self.store.save()
        ctx.emit("operator", action="start", item=args.item)
        self.ask_publish()
        return self.store.brief()

    # ----------------------------------------------------------------- the run in hand
    def _engine(self) -> Engine:
        engine = self.engine
        if engine is None or engine.state in FINISHED:
            raise Refused("no run is live on this bench" + (f" ({len(self.store.queue)} queued, the queue held: "
                          "rainbot-svc queue start)" if self.store.held and self.store.queue else ""),
                          code="no_run")
        return engine

    @command("pause", NoArgs, motion=False)
    def pause(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """Pause the run in hand at the next unit boundary."""
        engine = self._engine()
        engine.request_pause()
        ctx.emit("operator", action="pause")
        return self.state_data()

    @command("resume", NoArgs, motion=False)
    def resume(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """Continue the run in hand, paused or waiting for the operator."""
        engine = self._engine()
        engine.request_resume()
        ctx.emit("operator", action="resume")
        return self.state_data()

    @command("abort", NoArgs, motion=False)
    def abort(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """Stop the run in hand at the next unit boundary (at once, if paused or waiting); its log stays
        resumable."""
        engine = self._engine()
        engine.request_abort()
        ctx.emit("operator", action="abort")
        deadline = time.monotonic() + 2.0  # answer with the run ended, when it ends at once
        while engine.state not in FINISHED and time.monotonic() < deadline:
            time.sleep(0.02)
        return {**self.state_data(), **engine.state_data()}  # the run's own state, ended or about to

    @command("log", ItemRef, motion=False)
    def run_log(self, args: ItemRef, ctx: Context) -> dict[str, Any]:
        """A run's start record (the deck as it found it): a Python protocol is listed against it to resume."""
        found = self.store.find(args.item)
        path = found.log if found is not None else args.item
        start = next((r for r in JsonLog(path).read() if r.get("kind") == "start"), None) if Path(path).is_file() \
            else None
        if start is None:
            raise BadInput(f"item: no run log for {args.item!r} on the run service's host", field="item")
        return {"log": path, "start": start}

    # ----------------------------------------------------------------- the deck: its one writer
    @command("deck", DeckVerb, motion=False)
    def deck(self, args: DeckVerb, ctx: Context) -> dict[str, Any]:
        """The tracked deck: `show` it; `refill-tips` (full racks put back: the run in hand books it while held);
        `reset` (every rack full, every well as the deck file says; refused while a run is live); `reload` (the
        deck file read again, the tracking kept)."""
        engine = self.engine
        live = engine is not None and engine.state in LIVE
        if args.action == "show":
            return {**self.owner.message().model_dump(mode="json"), "tips_left": self.owner.deck.tips_left()}
        if args.action == "refill-tips":
            if live:
                assert engine is not None
                done = engine.change_deck(DeckChange(action="refill-tips", rack=args.rack))
            else:
                done = {"freed": self.owner.refill(args.rack), "tips_left": self.owner.deck.tips_left()}
            ctx.emit("deck", action=args.action, rack=args.rack, freed=done["freed"], run=live)
            return {**done, "run": live}
        if live:
            raise Refused(f"a run is live and owns the deck: {args.action} only with no run going (abort it first: "
                          "rainbot-svc run-ctl abort)", code="run_live")
        if args.action == "reload":
            self.owner.reload()
            ctx.emit("deck", action=args.action)
            return {"reloaded": True, "tips_left": self.owner.deck.tips_left()}
        self.owner.reset()
        ended = self._end_resumable("the deck was reset since it stopped: it cannot be continued against it")
        ctx.emit("deck", action=args.action, ended=ended)
        self.ask_publish()
        return {"reset": True, "tips_left": self.owner.deck.tips_left(), "ended": ended}

    def _end_resumable(self, why: str) -> list[str]:
        """Runs that could still be continued can no longer be (the deck they tracked is gone)."""
        with self.store.lock:
            ended = [h.item for h in self.store.history if h.resumable]
            self.store.history = [h.model_copy(update={"resumable": False, "note": why}) if h.resumable else h
                                  for h in self.store.history]
            if ended:
                self.store.save()
        return ended

