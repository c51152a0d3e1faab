"""`rainbot-svc up`: a whole bench (router, simulated hardware, services) as supervised child processes."""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from .shared.config import BenchConfig, load_config
from .shared.errors import RainbotError


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: IO | None = None


@dataclass
class Supervisor:
    """Starts children in order, waits for each to be ready, and stops them all by PID."""

    config_path: Path
    log_dir: Path | None = None  # None: children write to our stderr
    children: list[Child] = field(default_factory=list)

    def start(self, name: str, args: list[str], ready: Callable[[], bool] | None = None,
              timeout: float = 20.0) -> Child:
        argv = [sys.executable, "-m", "rainbot", *args, "--config", str(self.config_path)]
        log = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            log = open(self.log_dir / f"{name}.log", "ab", buffering=0)  # noqa: SIM115 (closed in stop)
        env = dict(os.environ, RERUN_ANALYTICS="0", PYTHONUNBUFFERED="1")
        proc = subprocess.Popen(argv, stdout=log or sys.stderr, stderr=subprocess.STDOUT if log else None,
                                stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        child = Child(name, proc, log)
        self.children.append(child)
        deadline = time.monotonic() + timeout
        while ready is not None and not ready():
            if proc.poll() is not None:
                raise RainbotError(f"{name} exited with code {proc.returncode} while starting"
                                   + (f" (log: {self.log_dir / (name + '.log')})" if self.log_dir else ""))
            if time.monotonic() > deadline:
                raise RainbotError(f"{name} was not ready within {timeout:g} s")
            time.sleep(0.05)
        return child

    def stop_all(self, grace: float = 8.0) -> None:
        for child in reversed(self.children):
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for child in reversed(self.children):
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


def free_port() -> int:
    """A free TCP port on loopback (for a router of our own)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_open(endpoint: str) -> Callable[[], bool]:
    """Ready check for a tcp/host:port endpoint."""
    host, _, port = endpoint.split("/", 1)[1].rpartition(":")

    def check() -> bool:
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=0.2):
                return True
        except OSError:
            return False

    return check


def bring_up(cfg: BenchConfig, config_path: Path, sup: Supervisor, *, sim: bool, router: bool = True) -> None:
    """Router, then the simulated bench (if sim), then each configured service, each waited for."""
    from .shared.lab import Lab

    if router:
        sup.start("router", ["router"], ready=port_open(cfg.router.listen[0]))
    if sim:
        from .services.bench.simconfig import sim_ports

        ports = sim_ports(cfg)
        sup.start("bench", ["bench"], ready=lambda: all(Path(p).exists() for p in ports), timeout=30)
    with Lab.connect(cfg) as lab:
        for name in cfg.services:
            sup.start(name, [name], ready=lambda n=name: n in lab.alive(), timeout=30)


def register(sub: argparse._SubParsersAction) -> None:
    from .cli import add_config

    p = sub.add_parser("up", help="start a whole bench (router + services) as child processes; Ctrl-C stops all")
    add_config(p)
    p.add_argument("--sim", action="store_true", help="also start the simulated bench (no hardware needed)")
    p.add_argument("--no-router", action="store_true", help="join an existing router instead of starting one")
    p.add_argument("--run-dir", default=None, help="with --sim and no --config: where the bench puts its ptys")
    p.set_defaults(func=cmd_up)


def cmd_up(args: argparse.Namespace) -> int:
    if args.config:
        config_path = Path(args.config)
        cfg = load_config(config_path)
    elif args.sim:
        from .services.bench.simconfig import sim_config

        run_dir = Path(args.run_dir or f"/tmp/rainbot-sim-{os.getpid()}")
        cfg = sim_config(run_dir)
        config_path = run_dir / "bench.toml"
        cfg.save(config_path)
    else:
        raise RainbotError("give --config BENCH.toml, or --sim for a simulated bench")
    sup = Supervisor(config_path)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    try:
        bring_up(cfg, config_path, sup, sim=args.sim, router=not args.no_router)
        print(f"bench up (config {config_path}):", flush=True)
        for c in sup.children:
            print(f"  {c.name:8s} pid {c.proc.pid}", flush=True)
        print("Ctrl-C stops every process.", flush=True)
        while not done.wait(0.5):
            dead = sup.dead()
            if dead:
                print(f"{dead[0].name} exited with code {dead[0].proc.returncode}; stopping the bench",
                      file=sys.stderr)
                return 1
    finally:
        sup.stop_all()
    return 0
