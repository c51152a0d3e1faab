"""`rainbot-svc up`: a whole bench (router, simulated hardware, services) as supervised child processes.

The supervisor is the bench's guardian. The moment an actuator's process exits abnormally it stops
that actuator's hardware directly (rainbot/guardian.py: M112 on the printer, every relay off) before
anything restarts; a service that is alive but stops answering its state query is killed and handled
the same way. Crashed children are restarted as systemd's `Restart=on-failure` would (back-off,
and a start limit), the router included; a restarted actuator comes up latched (its latch file says
why) and waits for `reset`. Every child is stopped by PID on SIGTERM, SIGINT and SIGHUP.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING

from .shared.config import BenchConfig, load_config
from .shared.errors import BadInput, RainbotError
from .shared.ports import free_port, port_open

if TYPE_CHECKING:
    from .lab import Lab

log = logging.getLogger(__name__)

BACKOFF_S = (0.2, 0.5, 1.0, 2.0, 4.0, 8.0)  # before the 1st, 2nd, ... restart
START_LIMIT = (5, 60.0)  # at most this many restarts within this many seconds, then give up
HEALTH_PERIOD_S = 1.0
HUNG_AFTER = 3  # consecutive unanswered state queries that make a running service "hung"


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen
    log: IO | None = None
    restart: bool = True
    ready: Callable[[], bool] | None = None
    restarts: list[float] = field(default_factory=list)
    silent: int = 0  # consecutive health checks without an answer
    answered: bool = False  # it was ready, or has answered a health check, since it was (re)started
    gave_up: bool = False


@dataclass
class Event:
    t: float
    name: str
    kind: str  # exited, halted, restarted, gave_up, hung
    detail: str = ""


@dataclass
class Supervisor:
    """Starts children in order, waits for each to be ready, watches them, and stops them all by PID."""

    config_path: Path
    log_dir: Path | None = None  # None: children write to our stderr
    children: list[Child] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    on_event: Callable[[Event], None] | None = None
    start_limit: tuple[int, float] = START_LIMIT
    _stopping: threading.Event = field(default_factory=threading.Event)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def _spawn(self, name: str, argv: list[str]) -> tuple[subprocess.Popen, IO | None]:
        log = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            log = open(self.log_dir / f"{name}.log", "ab", buffering=0)  # noqa: SIM115 (closed in stop)
        env = dict(os.environ, RERUN_ANALYTICS="0", PYTHONUNBUFFERED="1")
        proc = subprocess.Popen(argv, stdout=log or sys.stderr, stderr=subprocess.STDOUT if log else None,
                                stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        return proc, log

    def start(self, name: str, args: list[str], ready: Callable[[], bool] | None = None,
              timeout: float = 20.0, restart: bool = True) -> Child:
        argv = [sys.executable, "-m", "rainbot", *args, "--config", str(self.config_path)]
        proc, log = self._spawn(name, argv)
        child = Child(name, argv, proc, log, restart, ready)
        with self._lock:
            self.children.append(child)
        self._wait_ready(child, timeout)
        child.answered = child.ready is not None  # ready means it was on the bus, answering
        threading.Thread(target=self._watch, args=(child, proc), name=f"watch-{name}", daemon=True).start()
        return child

    def _wait_ready(self, child: Child, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while child.ready is not None and not child.ready():
            if child.proc.poll() is not None:
                raise RainbotError(f"{child.name} exited with code {child.proc.returncode} while starting"
                                   + (f" (log: {self.log_dir / (child.name + '.log')})" if self.log_dir else ""))
            if time.monotonic() > deadline:
                raise RainbotError(f"{child.name} was not ready within {timeout:g} s")
            time.sleep(0.05)

    def _note(self, name: str, kind: str, detail: str = "") -> None:
        ev = Event(time.monotonic(), name, kind, detail)
        self.events.append(ev)
        if self.on_event is not None:
            self.on_event(ev)

    # ----------------------------------------------------------------- the guardian
    def _watch(self, child: Child, proc: subprocess.Popen) -> None:
        code = proc.wait()  # returns the moment the child dies
        if self._stopping.is_set() or child.proc is not proc:
            return
        self._note(child.name, "exited", f"code {code}")
        if code != 0:
            self._halt(child.name, f"it exited with code {code}")
        if code == 0 or not child.restart:
            return
        now = time.monotonic()
        limit, window = self.start_limit
        child.restarts = [t for t in child.restarts if now - t < window]
        if len(child.restarts) >= limit:
            child.gave_up = True
            self._note(child.name, "gave_up", f"{limit} restarts within {window:g} s")
            return
        if self._stopping.wait(BACKOFF_S[min(len(child.restarts), len(BACKOFF_S) - 1)]):
            return
        child.restarts.append(time.monotonic())
        new, log = self._spawn(child.name, child.argv)
        if child.log is not None:
            child.log.close()
        child.proc, child.log, child.silent, child.answered = new, log, 0, False
        self._note(child.name, "restarted", f"pid {new.pid}")
        threading.Thread(target=self._watch, args=(child, new), name=f"watch-{child.name}", daemon=True).start()

    def _halt(self, name: str, why: str) -> None:
        from .shared.registry import is_actuator

        if not is_actuator(name):
            return
        from .guardian import halt_service

        res = halt_service(load_config(self.config_path), name, why)
        self._note(name, "halted", f"{'ok' if res.ok else 'FAILED'} in {res.ms:.0f} ms: {res.detail}")

    def watch_health(self, lab) -> threading.Thread:  # lab: Lab
        """Kill (and so halt and restart) a service that is alive but no longer answers its state query."""

        def loop() -> None:
            import zenoh

            while not self._stopping.wait(HEALTH_PERIOD_S):
                try:
                    check()
                except zenoh.ZError:
                    if lab.session.is_closed():  # the session it watches through has closed: the job is ending
                        return
                    log.warning("health check failed; trying again in %.1f s", HEALTH_PERIOD_S)

        def check() -> None:
            if not list(lab.session.info.routers_zid()):  # the bus itself is away: nobody can answer, none is hung
                return
            alive = lab.alive()
            for child in list(self.children):
                if child.name not in lab.config.services or child.proc.poll() is not None:
                    continue
                answered = child.name in alive and lab.state(child.name, timeout=HEALTH_PERIOD_S) is not None
                child.silent = 0 if answered else child.silent + 1
                child.answered = child.answered or answered
                # Its process runs, yet it has stopped answering: a hang (a frozen process soon drops off the
                # bus too, its link silent for the dead-man time; that is no excuse).
                if child.silent >= HUNG_AFTER and child.answered:
                    self._note(child.name, "hung", f"{child.silent} state queries unanswered: killed")
                    child.silent = 0
                    child.proc.kill()  # the watcher halts its hardware and restarts it

        t = threading.Thread(target=loop, name="health", daemon=True)
        t.start()
        return t

    # ----------------------------------------------------------------- shutdown
    def stop_all(self, grace: float = 8.0) -> None:
        """Every child stopped by PID: the services first (each drives its hardware safe, a pulse cut short is
        booked), then the simulated hardware they drove (it outlives them, as a real bench does), then the router
        they all talk through."""
        self._stopping.set()
        with self._lock:
            children = list(reversed(self.children))
        for tier in (0, 1, 2):
            group = [c for c in children if {"bench": 1, "router": 2}.get(c.name, 0) == tier]
            for child in group:
                if child.proc.poll() is None:
                    child.proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + grace
            for child in group:
                try:
                    child.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    child.proc.kill()
                    child.proc.wait(timeout=5)
                if child.log:
                    child.log.close()
        self.children.clear()

    def dead(self) -> list[Child]:
        return [c for c in self.children if c.proc.poll() is not None]


def bring_up(cfg: BenchConfig, config_path: Path, sup: Supervisor, *, sim: bool, router: bool = True) -> None:
    """Router, then the simulated bench (if sim), then each configured service, each waited for."""
    from .lab import Lab

    if router:
        sup.start("router", ["router"], ready=port_open(cfg.router.listen[0]))
    if sim:
        from .services.bench.simconfig import sim_ports

        ports = sim_ports(cfg)
        sup.start("bench", ["bench"], ready=lambda: all(Path(p).exists() for p in ports), timeout=30)
    from .shared.registry import service_info

    with Lab.connect(cfg) as lab:
        for name in cfg.services:
            info = service_info(name)
            sup.start(name, [info.process if info else name], ready=lambda n=name: n in lab.alive(), timeout=30)


def start_twin(sup: Supervisor, lab: Lab, out_dir: Path, web_port: int = 0, grpc_port: int = 0,
               cells: list[str] | None = None) -> str | None:
    """The live twin (recording out_dir/bench.rrd and out_dir/buslog), serving its viewer on loopback; its
    page's URL, or None when rerun-sdk is not installed (everything else runs without it). `cells`: a
    fleet's twin, a tab per cell and an overview."""
    import importlib.util

    if importlib.util.find_spec("rerun") is None:
        return None
    from .services.twin.viewer import ServeOptions, urls

    opts = ServeOptions(grpc_port=grpc_port or free_port(), web_port=web_port or free_port())
    sup.start("twin", ["twin", "--out", str(out_dir), "--web-port", str(opts.web_port), "--grpc-port",
                       str(opts.grpc_port), *fleet_args(cells)], ready=lambda: "twin" in lab.alive(), timeout=60)
    return urls(opts)[0]


def fleet_args(cells: list[str] | None) -> list[str]:
    return ["--cells", ",".join(cells)] if cells else []


def start_console(sup: Supervisor, lab: Lab, port: int = 0, cells: list[str] | None = None) -> str | None:
    """The browser console on loopback (`cells`: a panel each) and the operators' gate it logs operators in
    through; the console's URL, or None when aiohttp is not installed."""
    import importlib.util

    if importlib.util.find_spec("aiohttp") is None:
        return None
    port = port or free_port()
    # The gate first: it holds the operators' logins and runs what the console asks for them (services/gate).
    sup.start("gate", ["gate", *fleet_args(cells)], ready=lambda: "gate" in lab.alive(), timeout=30)
    sup.start("console", ["console", "--port", str(port), *fleet_args(cells)],
              ready=port_open(f"tcp/127.0.0.1:{port}"), timeout=30)
    return f"http://127.0.0.1:{port}/"


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """While the children are being stopped, a second Ctrl-C or SIGTERM must not cut that short."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    sigs = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
    old = {sig: signal.signal(sig, signal.SIG_IGN) for sig in sigs}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def stop_on_signals(done: threading.Event) -> None:
    """SIGTERM (systemd, a CI timeout), SIGINT (Ctrl-C) and SIGHUP (the terminal closed) all mean: stop."""
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda *_: done.set())


def register(sub: argparse._SubParsersAction) -> None:
    from .cli import sim_speed

    p = sub.add_parser("up", help="start a whole bench (router + services) as supervised child processes; "
                       "Ctrl-C stops all")
    # Not add_config's: `up --sim` writes a simulated bench's own config, so an exported RAINBOT_CONFIG must not
    # silently start another bench instead (it is used without --sim, and said to be ignored with it).
    p.add_argument("--config", "-c", default=None,
                   help="bench config TOML (default: $RAINBOT_CONFIG; with --sim, a config of its own)")
    p.add_argument("--sim", action="store_true", help="also start the simulated bench (no hardware needed)")
    p.add_argument("--no-router", action="store_true", help="join an existing router instead of starting one")
    p.add_argument("--no-twin", action="store_true", help="with --sim: do not start the live twin")
    p.add_argument("--no-console", action="store_true", help="with --sim: do not start the browser console")
    p.add_argument("--cells", type=int, default=1, metavar="N",
                   help="with --sim and no --config: N benches side by side on one router (cells bench1..benchN, "
                        "each its own seed, pipette bias, LED and dye bottles), one twin and one console for all")
    p.add_argument("--camera", action="store_true",
                   help="with --sim and no --config: also the simulated webcam and the camera service")
    p.add_argument("--port", type=int, default=7447,
                   help="with --sim and no --config: the loopback router's port (default 7447, the default config's)")
    p.add_argument("--deck", default=None, metavar="DECK.toml",
                   help="with --sim and no --config: the simulated bench's deck (default the shipped example, "
                        "deploy/deck.example.toml): try your own deck file before the printer runs it")
    p.add_argument("--run-dir", default=None,
                   help="with --sim and no --config: the simulated bench's folder (its bench.toml, ptys, deck state "
                        "and logs); default $TMPDIR/rainbot-sim, i.e. /tmp/rainbot-sim")
    p.add_argument("--speed", type=sim_speed, default=None,
                   help="with --sim and no --config: the simulated benches run this many times real time (default: "
                        "the simulator's own, x80; slower to watch the twin at a gentler pace)")
    p.set_defaults(func=cmd_up)


def cmd_up(args: argparse.Namespace) -> int:
    env = os.environ.get("RAINBOT_CONFIG")
    if args.config is None and env:
        if args.sim:
            print(f"up --sim: ignoring RAINBOT_CONFIG={env} (a simulated bench writes its own config, "
                  f"{Path(args.run_dir or Path(tempfile.gettempdir()) / 'rainbot-sim') / 'bench.toml'}, from --port, "
                  "--run-dir, --deck, --speed, --cells and --camera; give --config to run that bench instead)",
                  file=sys.stderr, flush=True)
        else:
            args.config = env
    if args.config:
        given = [f"--{k.replace('_', '-')}" for k in ("port", "run_dir", "camera")
                 if getattr(args, k) not in (None, False, 7447)]
        if given:
            raise BadInput(f"{given[0]}: with --sim and no --config only (a bench config names its own)",
                           field=given[0].lstrip("-").replace("-", "_"))
    if args.cells < 1 or args.cells > 16:
        raise BadInput(f"--cells: {args.cells} is not 1-16", field="cells")
    if args.cells > 1 and (args.config or not args.sim):
        raise BadInput("--cells: with --sim only (a real fleet is one `up --config` per bench)", field="cells")
    if args.deck and (args.config or not args.sim):
        raise BadInput("--deck: with --sim only (a bench config names its own deck)", field="deck")
    if args.speed is not None and (args.config or not args.sim):
        raise BadInput("--speed: with --sim only (a bench config's [clock] scale says its own)", field="speed")
    if args.config:
        config_path = Path(args.config)
        cfgs = [load_config(config_path)]
        paths = [config_path]
    elif args.sim:
        run_dir = Path(args.run_dir or Path(tempfile.gettempdir()) / "rainbot-sim")
        run_dir.mkdir(parents=True, exist_ok=True)
        from .services.bench.simconfig import fleet_configs

        deck = Path(args.deck).resolve() if args.deck else None
        cfgs = fleet_configs(run_dir, args.cells, args.port, args.camera, speed=args.speed, deck=deck)
        if deck is not None:  # refused here, naming the labware, before anything starts
            from .services.gantry.config import bench_deck

            bench_deck(cfgs[0], state=False)
        _refuse_taken(cfgs[0], router=not args.no_router)  # before anything is written or started
        held = _hold_run_dir(run_dir)  # noqa: F841 (held open for as long as this bench is up)
        paths = []
        for cfg in cfgs:
            if args.camera:
                cfg.services.append("camera")
            paths.append(cfg.path("bench.toml") if args.cells > 1 else run_dir / "bench.toml")
            cfg.save(paths[-1])
    else:
        raise RainbotError("give --config BENCH.toml, or --sim for a simulated bench")
    if len(cfgs) > 1:
        return _up_fleet(cfgs, paths, args)
    cfg, config_path = cfgs[0], paths[0]
    if not args.sim:
        _refuse_taken(cfg, router=not args.no_router)
    sup = Supervisor(config_path, on_event=lambda ev: print(f"up: {ev.name} {ev.kind} {ev.detail}",
                                                             file=sys.stderr, flush=True))
    done = threading.Event()
    stop_on_signals(done)
    try:
        bring_up(cfg, config_path, sup, sim=args.sim, router=not args.no_router)
        from .lab import Lab

        with Lab.connect(cfg) as lab:
            url = None if args.no_twin or not args.sim else start_twin(sup, lab, config_path.parent / "twin")
            console = None if args.no_console or not args.sim else start_console(sup, lab)
            sup.watch_health(lab)
            print(f"bench up (config {config_path}):", flush=True)
            for c in sup.children:
                print(f"  {c.name:8s} pid {c.proc.pid}", flush=True)
            if url:
                print(f"twin: open {url}", flush=True)
            if console:
                print(f"console: open {console}   (E-STOP, run control, approvals; on a phone too)", flush=True)
            print(f"try: rainbot-svc status -c {config_path}   (or export RAINBOT_CONFIG={config_path})",
                  flush=True)
            print("Ctrl-C stops every process.", flush=True)
            while not done.wait(0.5):
                pass
    finally:
        with signals_held():
            sup.stop_all()
    return 0


def _refuse_taken(cfg: BenchConfig, router: bool) -> None:
    """`up` starts its own router, or none: a router port someone already has is an error (exit 2), never a reason
    to join whatever listens there (the services would be another bench's, under its keys)."""
    from .shared.errors import Refused
    from .shared.ports import port_taken

    if not router:
        return
    for ep in cfg.router.listen:
        if port_taken(ep):
            raise Refused(f"the router's port {ep} is taken (another bench's router? rainbot-svc status shows it): "
                          "nothing was started. Stop that bench, give this one another port (--port N), or join "
                          "that router on purpose (--no-router)", code="port_taken")


def _hold_run_dir(run_dir: Path) -> IO:
    """A simulated bench's folder is one bench's: a second `up --sim` on it is refused, naming the first."""
    import fcntl

    from .shared.errors import Refused

    lock = open(run_dir / "up.lock", "a+")  # noqa: SIM115 (held open while the bench is up)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.seek(0)
        pid = lock.read().strip() or "?"
        lock.close()
        raise Refused(f"{run_dir} is another simulated bench's (its up has pid {pid}): stop it, or give this one "
                      "its own folder (--run-dir)", code="run_dir_taken") from None
    lock.truncate(0)
    lock.write(str(os.getpid()))
    lock.flush()
    return lock


def _up_fleet(cfgs: list[BenchConfig], paths: list[Path], args: argparse.Namespace) -> int:
    """Each cell its own supervisor (its bench and services, watched); the first also runs the router."""
    from .lab import Lab

    sups = [Supervisor(p, on_event=lambda ev, c=c.cell: print(f"up: {c}/{ev.name} {ev.kind} {ev.detail}",
                                                               file=sys.stderr, flush=True))
            for c, p in zip(cfgs, paths, strict=True)]
    done = threading.Event()
    stop_on_signals(done)
    labs: list[Lab] = []
    try:
        for k, (cfg, path, sup) in enumerate(zip(cfgs, paths, sups, strict=True)):
            bring_up(cfg, path, sup, sim=True, router=k == 0 and not args.no_router)
            labs.append(Lab.connect(cfg))
            sup.watch_health(labs[-1])
        cells = [c.cell for c in cfgs]
        url = None if args.no_twin else start_twin(sups[0], labs[0], paths[0].parent.parent / "twin", cells=cells)
        console = None if args.no_console else start_console(sups[0], labs[0], cells=cells)
        print(f"{len(cfgs)} benches up on one router:", flush=True)
        for cfg, path, sup in zip(cfgs, paths, sups, strict=True):
            print(f"  {cfg.cell}: {', '.join(c.name for c in sup.children)} (config {path})", flush=True)
        if url:
            print(f"twin: open {url}   (an overview and a tab per cell)", flush=True)
        if console:
            print(f"console: open {console}   (a panel per cell; its E-STOP stops every cell)", flush=True)
        print(f"try: rainbot-svc status --all-cells -c {paths[0]}", flush=True)
        print("Ctrl-C stops every process.", flush=True)
        while not done.wait(0.5):
            pass
    finally:
        with signals_held():
            for lab in labs:
                lab.close()
            for sup in reversed(sups):
                sup.stop_all()
    return 0
