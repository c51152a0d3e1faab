"""The guardian: a whole simulated bench under the `up` supervisor (x20 time), timed through its faults.

- gantry killed (SIGKILL) in a long move: kill to the simulated printer in `shutdown` (the guardian's
  M112), and the supervisor's restart to the new gantry declared (latched) on the bus;
- router killed: its restart to every service back on the bus.

Every time is the wall clock of this process polling the bench's truth or the bus every 5 ms, so
each figure carries up to ~5 ms of polling on top. Prints p50/p99/max per figure.

    .venv/bin/python benchmarks/guardian.py --trials 10
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("RERUN_ANALYTICS", "0")

from rainbot.lab import Lab
from rainbot.services.bench.harness import simulated_bench
from rainbot.services.bench.simconfig import sim_config
from rainbot.shared.ports import free_port

from rainbot.up import Supervisor
from tests.conftest import in_background

SERVICES = {"gantry", "pipette", "sensor", "bench"}


def until(cond, timeout: float, what: str) -> float:
    """Poll every 5 ms; the monotonic time at which cond() first held."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if cond():
                return time.monotonic()
        except Exception:  # a service restarting answers nothing for a moment
            pass
        time.sleep(0.005)
    raise TimeoutError(what)


def kill_gantry(sup: Supervisor, lab: Lab) -> tuple[float, float]:
    lab.gantry.home()
    th = in_background(lambda: lab.gantry.move_to(420, 420, 500, speed=5.0))
    until(lambda: lab.state("gantry").data["moving"], 5, "moving")
    child = next(c for c in sup.children if c.name == "gantry")
    old = child.proc
    n_restarts = sum(e.kind == "restarted" and e.name == "gantry" for e in sup.events)
    t_kill = time.monotonic()
    old.kill()
    t_stop = until(lambda: lab.call("bench", "truth")["printer_state"] == "shutdown", 5, "printer stopped")
    until(lambda: sum(e.kind == "restarted" and e.name == "gantry" for e in sup.events) > n_restarts, 30,
          "restarted")
    t_restart = [e.t for e in sup.events if e.kind == "restarted" and e.name == "gantry"][-1]
    t_ready = until(lambda: "gantry" in lab.alive() and lab.state("gantry").estopped, 30, "restarted gantry declared")
    th.join(10)
    lab.reset("gantry")
    return (t_stop - t_kill) * 1000, (t_ready - t_restart) * 1000


def kill_router(sup: Supervisor, lab: Lab) -> float:
    child = next(c for c in sup.children if c.name == "router")
    n_restarts = sum(e.kind == "restarted" and e.name == "router" for e in sup.events)
    child.proc.kill()
    until(lambda: sum(e.kind == "restarted" and e.name == "router" for e in sup.events) > n_restarts, 30,
          "router restarted")
    t_restart = [e.t for e in sup.events if e.kind == "restarted" and e.name == "router"][-1]
    t_back = until(lambda: lab.alive() >= SERVICES, 30, "services back")
    return (t_back - t_restart) * 1000


def summary(name: str, xs: list[float]) -> str:
    xs = sorted(xs)
    p99 = xs[min(len(xs) - 1, round(0.99 * (len(xs) - 1)))]
    return f"{name}: n={len(xs)} p50 {statistics.median(xs):.0f} ms, p99 {p99:.0f} ms, max {xs[-1]:.0f} ms"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=10)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    cfg = sim_config(tmp / "run", router_port=free_port(), speed=20.0)
    stop, ready, back = [], [], []
    with simulated_bench(cfg, tmp, watch=True, start_limit=(10 * a.trials, 60.0)) as (sup, lab, _path):
        for _ in range(a.trials):
            s, r = kill_gantry(sup, lab)
            stop.append(s)
            ready.append(r)
        for _ in range(a.trials):
            back.append(kill_router(sup, lab))
    print(summary("gantry SIGKILL mid-move -> printer shutdown (guardian M112)", stop))
    print(summary("gantry restarted -> declared, latched", ready))
    print(summary("router restarted -> gantry, pipette, sensor, bench back on the bus", back))
    return 0


if __name__ == "__main__":
    sys.exit(main())
