"""Shared fixtures: a loopback router, bench configs, and processes killed by PID."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from rainbot.shared.ports import free_port, port_open

os.environ["RERUN_ANALYTICS"] = "0"
# The suite starts hundreds of Python processes (services, benches, commands, its workers): where the
# environment sets PYTHONDONTWRITEBYTECODE (this machine's does), each compiled rainbot's sources again and
# each worker rewrote every test module again (about 0.1 s of CPU a process, 3 s a worker). Caches as usual.
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
sys.dont_write_bytecode = False
REPO = Path(__file__).resolve().parents[1]
# The published bench with every labware drawn by its geometry (the shipped deck takes its labware from the
# Labware Library): for drawn labware's own tests, and the liquid physics' (its tubes are 10 mm below the rim).
DRAWN_DECK = REPO / "tests" / "data" / "deck-drawn.toml"
# Volumes against what was asked, on a simulated bench: every relay pulse is as long as asked whatever the
# load (the bench's shared time stands still while the pulse's timer is late: shared/clock.py), so what is
# left is the simulated actuator's own volume error (world.DISPENSE_CV, 0.25 % per actuation).
VOL_REL = 0.02
# The tracked deck against the world's truth: the pipette books the on-time it measured, the world the
# plunger's travel between the frames' arrivals; they differ by that same actuator error.
TRACK_REL = 0.015


# ----------------------------------------------------------------- the suite's order, and tests that run alone
# The modules that take minutes, longest first (each the sum of its tests' times in a whole-suite run on the
# 2-core machine): a module's tests run on one worker, so the longest start first and the short ones fill in.
LONGEST_FIRST = ("test_docs", "test_demo", "test_fleet_campaign", "test_campaign", "test_runner",
                 "test_stop_never_lies", "test_real_hosts", "test_console", "test_commands", "test_demo_fleet",
                 "test_camera", "test_doctor", "test_fleet_sites", "test_attacks", "test_calibration")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The longest modules first, then the other modules that hold slow tests, then the rest, and the modules
    with a test marked `alone` last, when the other workers are finishing anyway (stable within each; xdist
    hands out modules in this order: pyproject's addopts give --no-loadscope-reorder)."""
    alone_modules = {item.module.__name__ for item in items if item.get_closest_marker("alone")}
    slow_modules = {item.module.__name__ for item in items if item.get_closest_marker("slow")}

    def rank(item: pytest.Item) -> tuple[int, int]:
        module = item.module.__name__
        short = module.rsplit(".", 1)[-1]
        if module in alone_modules:
            return (3, 0)
        if short in LONGEST_FIRST:
            return (0, LONGEST_FIRST.index(short))
        return (1 if module in slow_modules else 2, 0)

    items.sort(key=rank)


@pytest.fixture(autouse=True)
def _alone_or_together(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """A test marked `alone` (the browser's viewer, drawn by a software rasteriser that needs both cores) waits
    for the other workers' tests to end and keeps new ones from starting; every other test runs beside the
    rest. Two file locks in the session's shared folder: the gate gives a waiting `alone` test precedence."""
    import fcntl

    shared = tmp_path_factory.getbasetemp()
    shared = shared.parent if shared.name.startswith("popen-gw") else shared  # xdist: one folder per worker
    alone = request.node.get_closest_marker("alone") is not None
    with open(shared / "alone.gate", "a") as gate, open(shared / "alone.lock", "a") as lock:
        fcntl.flock(gate, fcntl.LOCK_EX)
        fcntl.flock(lock, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        if not alone:
            fcntl.flock(gate, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
            fcntl.flock(gate, fcntl.LOCK_UN)


def needs_tool(tool: str, package: str) -> pytest.MarkDecorator:
    """A test that needs a system tool: skipped, with the reason, on a machine without it; under CI (where
    .ci/run installs `package`) it runs, and fails if the tool is missing."""
    return pytest.mark.skipif(shutil.which(tool) is None and not os.environ.get("CI"),
                              reason=f"needs {tool} (apt install {package}; CI installs it)")


def wait_for(pred: Callable[[], bool], timeout: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def bench_truth(lab, timeout: float = 10.0) -> dict:
    """The simulator's truth. After a link's return its liveliness token and its queryable reach the router
    as two declarations, so a first ask can find no one to answer: ask again until it does."""
    from rainbot.shared.errors import CommandTimeout, NotAlive

    deadline = time.monotonic() + timeout
    while True:
        try:
            return lab.call("bench", "truth", timeout=5.0)
        except (NotAlive, CommandTimeout):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def dead_man_tripped(lab, services: tuple[str, ...], timeout: float = 10.0) -> None:
    """The run's driver is gone: each of `services` halts and latches, and says it was the dead-man."""
    wait_for(lambda: all(lab.state(s).estopped for s in services), timeout, f"the dead-man to latch {services}")
    for s in services:
        why = lab.state(s).latched_why or ""
        assert why.startswith("dead-man: the run's driver (run,") and "went silent" in why, (s, why)


def in_background(fn: Callable[[], object], *expected: type[BaseException]) -> threading.Thread:
    """Run `fn`, a long command an e-stop, a kill or a cut link will end, on a started daemon thread; the
    errors it is expected to end with (default: any) are swallowed."""

    swallowed = expected or (Exception,)

    def run() -> None:
        try:
            fn()
        except swallowed:
            pass

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def start_long_move(lab, speed: float, to: tuple[float, float, float] = (420.0, 420.0, 500.0),
                    timeout: float = 5.0, expected: tuple[type[BaseException], ...] = ()) -> threading.Thread:
    """Home, then a corner-to-corner move in the background (for a stop to cut short); returns its thread
    once the gantry reports moving."""
    lab.gantry.home()
    th = in_background(lambda: lab.gantry.move_to(*to, speed=speed), *expected)
    wait_for(lambda: (st := lab.state("gantry")) is not None and st.data["moving"], timeout, "the gantry moving")
    return th


class Procs:
    """Processes a test starts; every one is killed by PID at the end."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[subprocess.Popen] = []

    def start(self, argv: list[str], name: str, **env_extra: str) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "ab")  # noqa: SIM115
        env = dict(os.environ, PYTHONUNBUFFERED="1", RERUN_ANALYTICS="0", **env_extra)
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                             cwd=REPO)
        self.procs.append(p)
        return p

    def rainbot(self, *args: str, name: str, **env_extra: str) -> subprocess.Popen:
        return self.start([sys.executable, "-m", "rainbot", *args], name, **env_extra)

    def router(self, path: Path, port: int) -> subprocess.Popen:
        """A loopback router on the bench config at `path` (listening on `port`), once it takes connections."""
        p = self.rainbot("router", "--config", str(path), name="router")
        wait_for(port_open(f"tcp/127.0.0.1:{port}"), 10, "router")
        return p

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def stop_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=8)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    pr = Procs(tmp_path)
    yield pr
    pr.stop_all()


@pytest.fixture
def router(procs: Procs, tmp_path: Path):
    """A loopback router process; returns a bench config (path, object) pointing at it."""
    from rainbot.services.bench.simconfig import sim_config

    port = free_port()
    cfg = sim_config(tmp_path / "run", router_port=port, speed=20.0, deck=DRAWN_DECK)
    path = tmp_path / "bench.toml"
    cfg.save(path)
    procs.rainbot("router", "--config", str(path), name="router")

    wait_for(port_open(f"tcp/127.0.0.1:{port}"), 10, "router")
    return path, cfg


def at_sim_speed(router) -> Path:
    """The router fixture's bench at the simulator's own speed (SIM_SPEED), for a test whose time is the
    bench's: the fixture's x20 is for the tests that race a slow move. Set before the bench starts."""
    from rainbot.services.bench.simconfig import SIM_SPEED

    path, cfg = router
    cfg.clock.scale = SIM_SPEED
    cfg.save(path)
    return path


@pytest.fixture
def bare_router(router):
    """The router, with a bench config that declares no service (tests that run their own actuators)."""
    path, cfg = router
    cfg.services = []
    cfg.save(path)
    return path, cfg


@pytest.fixture
def two_cells(procs: Procs, bare_router, lab, tmp_path: Path):
    """An actuator in the router's cell (act1) and one in cell "b" (act2), each its own process; returns the
    configs' paths and cell b's Lab view."""
    path_a, cfg = bare_router
    cfg.cell = "b"
    path_b = tmp_path / "b.toml"
    cfg.save(path_b)
    for name, path in (("act1", path_a), ("act2", path_b)):
        procs.start([sys.executable, "-m", "tests.support.actuator", "--config", str(path), "--name", name], name)
    b = lab.for_cell("b")
    wait_for(lambda: "act1" in lab.alive() and "act2" in b.alive(), 20, "an actuator in each cell")
    return path_a, path_b, b


@pytest.fixture
def lab(router):
    from rainbot.lab import Lab

    path, _cfg = router
    with Lab.connect(path) as lab:
        yield lab
