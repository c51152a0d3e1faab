"""The service base: lifecycle, commands as queryables, the latched e-stop, state publication.

A device service subclasses `Service`, declares its commands with `@command`, and implements the
hooks `open`, `make_safe`, `halt`, `reset_device`, `close` and `state_data` (and `on_bus` for what else it
declares on the bus). The base guarantees:

* start: devices opened and driven safe, then the queryables, `on_bus`'s subscribers, the first state, and
  the liveliness token last: a service seen alive answers and listens;
* every command runs off the Zenoh callback thread and is answered when it has finished or failed;
* the e-stop queryable is answered at once, even while a long command runs: halt, latch, ack;
* a latched service refuses every motion command until `cmd/reset`;
* an actuator halts and latches when a run's driver or its router is lost (the dead-man, shared/deadman.py);
* state is published on change and at least at `min_state_hz`;
* SIGTERM/SIGINT: abort, safe again, undeclare, exit 0; SIGUSR1: every thread's stack to stderr.
"""

from __future__ import annotations

import faulthandler
import gc
import logging
import os
import queue
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import zenoh

from . import messages as m
from .bus import open_session
from .clock import Clock
from .config import BenchConfig
from .deadman import Deadman
from .errors import BadInput, EStopped, RainbotError, Refused
from .keys import Keys
from .latch import LatchFile
from .sdnotify import Watchdog, notify

SWITCH_INTERVAL_S = 0.0002
HOST = socket.gethostname()
TWIN_CHECK_S = 1.0  # how long a starting service asks whether its key is already alive

log = logging.getLogger("rainbot.service")

A = TypeVar("A", bound=m.Args)


class NoArgs(m.Args):
    pass


@dataclass(frozen=True)
class CommandSpec:
    verb: str
    args: type[m.Args]
    motion: bool  # refused while latched; runs on the (single) motion worker
    fn: Callable[..., dict[str, Any] | None]
    doc: str = ""


def command(verb: str, args: type[m.Args] = NoArgs, *, motion: bool = True) -> Callable[[Callable], Callable]:
    """Register a method as the handler of `cmd/<verb>`: `fn(self, args, ctx) -> result dict`."""

    def deco(fn: Callable) -> Callable:
        fn.__rainbot_command__ = CommandSpec(verb, args, motion, fn, (fn.__doc__ or "").strip())
        return fn

    return deco


@dataclass
class Context:
    """What a running command knows about its call."""

    op: str
    verb: str
    service: Service

    def emit(self, kind: str, **data: Any) -> None:
        self.service.emit(kind, data, op=self.op)


@dataclass
class _Job:
    spec: CommandSpec
    args: m.Args
    cmd: m.Command
    query: zenoh.Query
    encoding: str
    queued_at: float = field(default_factory=time.monotonic)


class Service:
    name: ClassVar[str] = "service"
    actuator: ClassVar[bool] = True
    min_state_hz: ClassVar[float] = 1.0
    immediate_workers: ClassVar[int] = 2  # threads for the non-motion commands

    def __init__(self, config: BenchConfig, clock: Clock | None = None) -> None:
        self.config = config
        self.clock = clock or Clock.of(config)  # a test's own clock, or the bench's [clock]
        self.keys = Keys(config.cell)
        self.session: zenoh.Session | None = None
        self.fault: str | None = None
        self.latch_file = LatchFile.of(config, self.name) if self.actuator else None
        self.latched_why: str | None = None
        self._latched = threading.Event()
        self._latch_record = threading.Lock()  # a latch's record and a reset's clearing, one at a time
        self._abort = threading.Event()
        self._stop = threading.Event()
        self._state_dirty = threading.Event()  # wakes the state loop: a publish is asked for, or the rate changed
        self._publish_asked = False  # set by callbacks that must not block on a put (the e-stop's)
        self._last_put = 0.0
        self._busy_verb: str | None = None
        self._seq = 0
        self._pub_lock = threading.Lock()
        self._jobs: queue.Queue[_Job | None] = queue.Queue()
        self._immediate = ThreadPoolExecutor(max_workers=self.immediate_workers, thread_name_prefix=f"{self.name}-cmd")
        self._declared: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._opened = False  # the device opened by start() (then stop() makes it safe)
        self._reconnecting = False
        self.commands: dict[str, CommandSpec] = {}
        for klass in reversed(type(self).__mro__):
            for attr in vars(klass).values():
                spec = getattr(attr, "__rainbot_command__", None)
                if spec is not None:
                    self.commands[spec.verb] = spec

    # ----------------------------------------------------------------- hooks for subclasses
    def open(self) -> None:
        """Open the device links."""

    def make_safe(self) -> None:
        """Drive every actuator to its safe state (relays off, motion stopped)."""

    def halt(self) -> None:
        """E-stop: stop at once. Called from a Zenoh thread; must not block. Default: make_safe."""
        self.make_safe()

    def reset_device(self) -> str:
        """Bring the device back after an e-stop (the latch is cleared after this returns); says what it did."""
        return "latch cleared"

    def close(self) -> None:
        """Close the device links."""

    def state_data(self) -> dict[str, Any]:
        return {}

    def state_hz(self) -> float:
        return self.min_state_hz

    def check_link(self) -> None:
        """Ask the device something cheap (run about once a second while idle); raise DeviceError(code="link")
        when it is gone. Default: nothing to check."""

    def reopen(self) -> None:
        """Open the device links again after a loss (raise while the device is still away)."""
        self.close()
        self.open()

    # ----------------------------------------------------------------- helpers for commands
    @property
    def estopped(self) -> bool:
        return self._latched.is_set()

    @property
    def busy(self) -> bool:
        return self._busy_verb is not None

    def check_abort(self) -> None:
        if self._abort.is_set():
            raise EStopped(f"{self.name}: stopped by e-stop")

    def sleep(self, seconds: float) -> None:
        """Sleep that an e-stop (or shutdown) interrupts with EStopped."""
        if self._abort.wait(max(0.0, seconds)):
            raise EStopped(f"{self.name}: stopped by e-stop")

    def publish_state(self) -> None:
        """Publish now (once), and let the state loop pick up a changed rate (moving: faster)."""
        self._put_state()
        self._state_dirty.set()

    def ask_publish(self) -> None:
        """Publish soon, from the state loop (for callbacks that must not wait on the bus)."""
        self._publish_asked = True
        self._state_dirty.set()

    def state(self) -> m.State:
        with self._pub_lock:
            self._seq += 1
            seq = self._seq
        return m.State(
            service=self.name,
            seq=seq,
            actuator=self.actuator,
            estopped=self.estopped,
            latched_why=self.latched_why if self.estopped else None,
            busy=self.busy,
            fault=self.fault,
            data=self.state_data(),
            host=HOST,
            pid=os.getpid(),
        )

    def emit(self, kind: str, data: dict[str, Any] | None = None, op: str | None = None) -> None:
        if self.session is None:
            return
        ev = m.Event(service=self.name, op=op, kind=kind, data=data or {})
        self.session.put(self.keys.event(self.name), m.encode(ev), encoding=m.MSGPACK)

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """The bus endpoint: the device made safe, the queryables, the threads, the state, then alive. What
        concerns the whole process is run()'s (a CLI may start several endpoints: a fleet's engines). Cut
        short (a failure, or Ctrl-C as it starts), what it had started is stopped again: a session left open
        keeps the process from exiting."""
        try:
            self._start()
        except BaseException:
            if self._opened:  # a device that did not open has nothing started to stop
                self.stop()
            elif self.session is not None:
                self.session.close()
                self.session = None
            raise

    def _start(self) -> None:
        # On the bus first, and alone under its key: a second gantry must not open the printer's port (or drive
        # the relays) of a bench another one is running.
        self.session = open_session(self.config.zenoh)
        s = self.session
        try:
            self._refuse_a_twin()
        except BaseException:
            self.session.close()
            self.session = None
            raise
        if self.latch_file is not None:  # latched before, or not shut down cleanly: start latched, say why
            latch = self.latch_file.starting()
            if latch.latched:
                self._latched.set()
                self.latched_why = latch.reason
                log.warning("%s: starts latched: %s", self.name, latch.reason)
        self.open()
        self._opened = True
        self.make_safe()
        self._declared.append(s.declare_queryable(self.keys.commands(self.name), self._on_command))
        self._declared.append(s.declare_subscriber(self.keys.commands(self.name), self._on_command_put))
        self._declared.append(s.declare_queryable(self.keys.estop(self.name), self._on_estop))
        self._declared.append(s.declare_queryable(self.keys.state(self.name), self._on_state_query))
        if self.actuator:
            self._declared.append(Deadman(s, self.keys, via_router=self.config.zenoh.mode == "client",
                                          busy=lambda: self.busy, trip=self.trip, stop=self._stop))
        for target, nm in ((self._motion_worker, "motion"), (self._state_loop, "state"), (self._monitor, "monitor")):
            t = threading.Thread(target=target, name=f"{self.name}-{nm}", daemon=True)
            t.start()
            self._threads.append(t)
        self.on_bus(s)
        self.publish_state()
        # Alive last: a peer that sees the token can immediately query state, commands and e-stop, and what it
        # publishes to the service's subscribers is heard.
        self._declared.append(s.liveliness().declare_token(self.keys.alive(self.name)))
        log.info("%s: up on %s", self.name, self.keys.root)

    def _refuse_a_twin(self) -> None:
        """Refuse to start when this cell already has a live service of this name (one bench per key), saying
        where the other one runs."""
        assert self.session is not None
        key = self.keys.alive(self.name)
        if not any(r.ok is not None for r in self.session.liveliness().get(key, timeout=TWIN_CHECK_S)):
            return
        where = "somewhere on the bus"
        for reply in self.session.get(self.keys.state(self.name), timeout=TWIN_CHECK_S):
            if reply.ok is None:
                continue
            try:
                st = m.decode(reply.ok.payload.to_bytes(), m.State, str(reply.ok.encoding))
            except RainbotError:
                continue
            where = f"on host {st.host or '?'}, pid {st.pid if st.pid is not None else '?'}"
        raise Refused(f"{self.name} of cell {self.config.cell!r} is already running ({where}): one bench per key. "
                      f"Stop that one first, or give this one another cell (its bench config's `cell`)",
                      code="already_running")

    def on_bus(self, session: zenoh.Session) -> None:
        """What the service declares on the bus besides its commands (its subscribers, a Lab client): before
        its liveliness token, so it listens by the time anyone sees it alive. Declared here go in _declared."""

    def stop(self) -> None:
        """Abort what runs, drive safe, undeclare, close. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._abort.set()
        self._state_dirty.set()  # wake the state loop now, not at its next period
        try:
            self.make_safe()
        except Exception:
            log.exception("%s: make_safe failed during shutdown", self.name)
        self._jobs.put(None)
        for t in self._threads:
            t.join(timeout=5)
        while True:  # answer what is still queued, so no caller waits for nothing
            try:
                job = self._jobs.get_nowait()
            except queue.Empty:
                break
            if job is not None:
                self._reply_error(job.query, job.cmd.op, RainbotError("service is shutting down"), job.encoding)
        self._immediate.shutdown(wait=True, cancel_futures=True)
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:
                pass
        self._declared.clear()
        if self.session is not None:
            self.session.close()
            self.session = None
        try:
            self.make_safe()
        except Exception:  # the link may already be gone; the first make_safe above was the one that mattered
            log.warning("%s: final make_safe failed", self.name)
        finally:
            self.close()
            if self.latch_file is not None:
                self.latch_file.stopped_cleanly()

    def run(self) -> int:
        """Run until SIGTERM/SIGINT; returns the process exit code (0 on a clean stop)."""
        done = threading.Event()

        def on_signal(signum: int, _frame: Any) -> None:
            done.set()

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        # A process that does not stop, or stops answering, says where each thread is: kill -USR1 PID
        # writes every thread's stack to stderr (its log), on a Pi with no debugger.
        faulthandler.register(signal.SIGUSR1, all_threads=True)
        # A thread waiting for the GIL waits up to the switch interval (5 ms by default): too coarse for
        # timed relays and the e-stop path, and x40 simulated time multiplies it.
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self.start()
        # The collector's full passes over everything start-up made take tens of ms with the GIL held: long
        # enough to skew a timed relay or a relay frame's arrival. Frozen objects are never scanned again.
        gc.collect()
        gc.freeze()
        notify("READY=1")  # systemd's Type=notify: started only now, alive on the bus
        try:
            while not done.wait(0.5):
                pass
        finally:
            notify("STOPPING=1")
            self.stop()
        return 0

    # ----------------------------------------------------------------- bus callbacks (Zenoh threads)
    def _halt_and_latch(self) -> float:
        """Latch (an actuator), abort what runs and halt; returns the halt's ms. A failed halt is a fault."""
        t0 = time.perf_counter()
        if self.actuator:  # non-actuators (sensor, bench) confirm but have nothing to latch
            self._latched.set()
            self._abort.set()
        try:
            self.halt()
        except Exception as exc:  # the ack still goes out; the fault is reported in state
            self.fault = f"halt failed: {exc}"
            log.exception("%s: halt failed", self.name)
        return (time.perf_counter() - t0) * 1000

    def trip(self, why: str, kind: str = "deadman") -> None:
        """Halt and latch as for an e-stop, saying why, and announce it as a `kind` event: the dead-man, or
        a device that stopped by itself (a printer shut down by anyone). A service already latched keeps
        its why."""
        if self.estopped:
            return
        self.latched_why = why  # in the first state that shows the latch, not only once the file is written
        halt_ms = self._halt_and_latch()
        log.warning("%s: %s", self.name, why)
        self._record_latch(why)
        self.ask_publish()
        self.emit(kind, {"why": why, "halt_ms": halt_ms})

    def _record_latch(self, why: str) -> None:
        """Say why the latch is set, in the state and in the latch file that outlives a crash. The e-stop
        records after its ack, so a reset may already have cleared the latch: then nothing is recorded."""
        with self._latch_record:
            if not self.estopped:
                return
            self.latched_why = why
            if self.latch_file is not None:
                self.latch_file.latch(why)

    def _on_estop(self, query: zenoh.Query) -> None:
        halt_ms = self._halt_and_latch()
        op, enc = "estop", _enc(query)
        try:
            if query.payload is not None and len(query.payload.to_bytes()):
                op = m.decode(query.payload.to_bytes(), m.Command, enc).op
        except RainbotError:
            pass  # a stop is a stop, whatever came with it
        ack = m.EStopAck(service=self.name, op=op, latched=self.estopped, halt_ms=halt_ms)
        query.reply(self.keys.estop(self.name), m.encode(ack, enc), encoding=enc)
        if self.actuator:  # after the ack: the latch file's fsync must not delay it
            self._record_latch(f"e-stop (op {op})")
        self.ask_publish()
        self.emit("estop", {"halt_ms": halt_ms}, op=op)

    def _on_state_query(self, query: zenoh.Query) -> None:
        enc = _enc(query)
        query.reply(self.keys.state(self.name), m.encode(self.state(), enc), encoding=enc)

    def _on_command_put(self, sample: zenoh.Sample) -> None:
        """A put on a command key does nothing; say so, where the sender can watch, instead of ignoring it."""
        verb = str(sample.key_expr).rsplit("/", 1)[-1]
        self.emit("not_a_query", {"key": str(sample.key_expr),
                                  "message": f"commands are queries: send {verb!r} as a get (zenoh get), "
                                             "not a put; nothing was done"})

    def _on_command(self, query: zenoh.Query) -> None:
        enc = _enc(query)
        verb = str(query.key_expr).rsplit("/", 1)[-1]
        op = "?"
        try:
            raw = query.payload.to_bytes() if query.payload is not None else b""
            cmd = m.decode(raw, m.Command, enc) if raw else m.Command()
            op = cmd.op
            spec = self.commands.get(verb)
            if spec is None:
                known = ", ".join(sorted(self.commands))
                raise BadInput(f"unknown verb {verb!r} for {self.name}; known: {known}", field="verb")
            args = m.parse_args(spec.args, cmd.args)
        except RainbotError as exc:
            self._reply_error(query, op, exc, enc)
            return
        job = _Job(spec, args, cmd, query, enc)
        if spec.motion:
            if self.estopped:
                self._reply_error(query, op, self._latched_error(verb), enc)
                return
            self._jobs.put(job)
        else:
            self._immediate.submit(self._run_job, job)

    # ----------------------------------------------------------------- workers
    def _latched_error(self, verb: str) -> EStopped:
        return EStopped(f"{self.name} is latched by an e-stop: {verb!r} refused until 'reset'")

    def _motion_worker(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            if self.estopped or self._stop.is_set():
                self._reply_error(job.query, job.cmd.op, self._latched_error(job.spec.verb), job.encoding)
                continue
            self._run_job(job)

    def _run_job(self, job: _Job) -> None:
        ctx = Context(op=job.cmd.op, verb=job.spec.verb, service=self)
        if job.spec.motion:
            self._busy_verb = job.spec.verb
            self.publish_state()
        try:
            result = job.spec.fn(self, job.args, ctx) or {}
        except RainbotError as exc:
            if exc.code == "link":
                self.link_lost(exc)
            self._reply_error(job.query, job.cmd.op, exc, job.encoding)
        except Exception as exc:  # a bug or a device fault must reach the caller, not kill the worker
            log.exception("%s: %s failed", self.name, job.spec.verb)
            self._reply_error(job.query, job.cmd.op, RainbotError(f"{type(exc).__name__}: {exc}"), job.encoding)
        else:
            reply = m.Reply(op=job.cmd.op, result=result)
            try:
                job.query.reply(job.query.key_expr, m.encode(reply, job.encoding), encoding=job.encoding)
            except Exception:
                log.exception("%s: could not reply to %s", self.name, job.spec.verb)
        finally:
            job.query.drop()
            if job.spec.motion:
                self._busy_verb = None
            self.publish_state()

    def _reply_error(self, query: zenoh.Query, op: str, exc: RainbotError, encoding: str) -> None:
        err = m.ErrorReply(op=op, kind=exc.kind, code=exc.code, message=exc.message, field=exc.field)
        try:
            query.reply_err(m.encode(err, encoding), encoding=encoding)
        except Exception:
            log.exception("%s: could not send error reply", self.name)

    def _put_state(self) -> None:
        if self.session is None:
            return
        self._last_put = time.monotonic()
        try:
            self.session.put(self.keys.state(self.name), m.encode(self.state()), encoding=m.MSGPACK)
        except Exception:
            if not self._stop.is_set():
                log.exception("%s: state publish failed", self.name)

    def _state_loop(self) -> None:
        """At least min_state_hz (state_hz while moving), and whatever ask_publish asks; a state that
        publish_state has just put is not put again."""
        watchdog = Watchdog()
        while not self._stop.is_set():
            watchdog.ping()  # this loop runs at >= 1 Hz while the service works: a hang stops the pings
            period = 1.0 / max(self.min_state_hz, self.state_hz())
            self._state_dirty.wait(timeout=max(0.0, period - (time.monotonic() - self._last_put)))
            if self._stop.is_set():
                return
            self._state_dirty.clear()
            if self._publish_asked or time.monotonic() - self._last_put >= period:
                self._publish_asked = False
                self._put_state()

    # ----------------------------------------------------------------- a device link lost, and back
    def link_lost(self, exc: RainbotError) -> None:
        """The device vanished (unplugged, its host restarted): latch, say so, reconnect in the background.
        Whatever it was doing is unknown: once back it is made safe, and motion needs a reset."""
        with self._pub_lock:
            if self._reconnecting:
                return
            self._reconnecting = True
        self.fault = f"device link lost ({exc.message}): reconnecting"
        if self.actuator:
            self._latched.set()
            self._abort.set()
            self._record_latch("the device link was lost")
        self.emit("fault", {"kind": "link_lost", "message": exc.message})
        self.publish_state()
        threading.Thread(target=self._reconnect, name=f"{self.name}-reconnect", daemon=True).start()

    def _reconnect(self) -> None:
        while not self._stop.wait(0.5):
            try:
                self.reopen()
                self.make_safe_after_loss()
            except RainbotError as exc:
                self.fault = f"device link lost ({exc.message}): reconnecting"
                continue
            except Exception as exc:  # a driver bug: keep trying, keep saying so
                self.fault = f"device link lost ({type(exc).__name__}: {exc}): reconnecting"
                continue
            self.fault = "the device link was lost and is back: its actuators were made safe; reset before motion"
            self.emit("fault", {"kind": "link_back"})
            self.publish_state()
            break
        with self._pub_lock:
            self._reconnecting = False

    def make_safe_after_loss(self) -> None:
        """Once a lost link is back (default: make_safe)."""
        self.make_safe()

    def _monitor(self) -> None:
        """About once a second while idle, ask the device something: a link that is gone is noticed."""
        while not self._stop.wait(1.0):
            if self.busy or self._reconnecting:
                continue
            try:
                self.check_link()
            except RainbotError as exc:
                if exc.code == "link":
                    self.link_lost(exc)
            except Exception:
                log.exception("%s: link check failed", self.name)

    # ----------------------------------------------------------------- built-in commands
    @command("reset", motion=False)
    def _reset(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """Clear the e-stop latch after bringing the device back (for the gantry: unhomed)."""
        deadline = time.monotonic() + 10
        while self.busy and time.monotonic() < deadline:  # let the aborted command unwind
            time.sleep(0.01)
        did = self.reset_device()
        self.fault = None
        self._abort.clear()
        with self._latch_record:
            self._latched.clear()
            self.latched_why = None
            if self.latch_file is not None:
                self.latch_file.clear()
        self.publish_state()
        ctx.emit("reset", did=did)
        return {"estopped": False, "did": did}

    @command("describe", motion=False)
    def _describe(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """The service's verbs and their argument schemas."""
        return {
            "service": self.name,
            "verbs": {
                v: {"motion": s.motion, "doc": s.doc, "args": s.args.model_json_schema()}
                for v, s in sorted(self.commands.items())
            },
        }


def _enc(query: zenoh.Query) -> str:
    """The query's encoding, in which it is answered."""
    raw = query.payload.to_bytes() if query.payload is not None else b""
    return m.payload_encoding(raw, query.encoding)
