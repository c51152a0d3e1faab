"""E-stop latency: 3 actuator processes each busy in a long command; time from the e-stop call to the
last confirmation, over N trials (reset between trials). Prints p50/p99 (ms).

Then the relay board: the pipette service on the simulated 8-channel LCUS board at x1 time (so its
10 ms frame spacing is real), the stirrer and the plunger on, e-stopped N times: the time from the
e-stop's arrival to every relay confirmed off by the board's own status read-back (the pipette's
state `all_off.ms`), goal <= 100 ms.

    .venv/bin/python benchmarks/estop.py --trials 200
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rainbot.lab import Lab
from rainbot.services.bench.simconfig import sim_config
from rainbot.shared.ports import free_port

from tests.conftest import Procs, in_background, wait_for


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=200)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    port = free_port()
    cfg = sim_config(tmp / "run", router_port=port)
    cfg.services = []  # only the three test actuators: a declared service that is down would fail the e-stop
    path = tmp / "bench.toml"
    cfg.save(path)
    procs = Procs(tmp)
    names = ["act1", "act2", "act3"]
    try:
        procs.rainbot("router", "--config", str(path), name="router")
        time.sleep(1.0)
        for n in names:
            procs.start([sys.executable, "-m", "tests.support.actuator", "--config", str(path), "--name", n], n)
        with Lab.connect(path) as lab:
            wait_for(lambda: set(names) <= lab.alive(), 20, "actuators")
            lat = []
            for _ in range(a.trials):
                ths = [in_background(lambda n=n: lab.call(n, "spin", seconds=30.0)) for n in names]
                wait_for(lambda: all(lab.state(n).busy for n in names), 10, "busy")
                t0 = time.perf_counter()
                res = lab.estop()
                last = max(res.latency_ms.values()) if len(res.acks) == 3 else float("inf")
                lat.append(last if res.ok else float("inf"))
                for t in ths:
                    t.join(5)
                for n in names:
                    lab.reset(n)
                del t0
        lat.sort()
        p50 = statistics.median(lat)
        p99 = lat[min(len(lat) - 1, int(0.99 * len(lat)))]
        print(f"e-stop to last of 3 acks over {len(lat)} trials: p50 {p50:.2f} ms, p99 {p99:.2f} ms, "
              f"max {lat[-1]:.2f} ms")
    finally:
        procs.stop_all()
    relay_all_off(min(a.trials, 50), tmp)
    relay_all_off_worst(min(a.trials, 50), tmp)
    return 0


def relay_all_off_worst(trials: int, tmp: Path) -> None:
    """All eight relays on (more than the pipette ever uses): the driver against the simulated board."""
    from rainbot.services.bench.relay_sim import LcusSim
    from rainbot.services.pipette.relay import LcusBoard

    sim = LcusSim(8)
    board = LcusBoard(sim.endpoint, 8)
    board.open()
    took = []
    try:
        for _ in range(trials):
            for ch in range(1, 9):
                board.set(ch, True)
            board.all_off()
            took.append(board.last_all_off_s * 1000)
            assert not any(sim.state.values())
    finally:
        board.close()
        sim.close()
    took.sort()
    print(f"relay board, all 8 relays on: all-off confirmed in p50 {statistics.median(took):.1f} ms, "
          f"p99 {took[min(len(took) - 1, int(0.99 * len(took)))]:.1f} ms, max {took[-1]:.1f} ms")


def relay_all_off(trials: int, tmp: Path) -> None:
    port = free_port()
    cfg = sim_config(tmp / "relay" / "run", router_port=port, speed=1.0, services=["pipette"])
    path = tmp / "relay" / "bench.toml"
    cfg.save(path)
    procs = Procs(tmp / "relay")
    try:
        procs.rainbot("router", "--config", str(path), name="router")
        time.sleep(1.0)
        procs.rainbot("bench", "--config", str(path), name="bench")
        with Lab.connect(path) as lab:
            wait_for(lambda: "bench" in lab.alive(), 20, "bench")
            procs.rainbot("pipette", "--config", str(path), name="pipette")
            wait_for(lambda: "pipette" in lab.alive(), 20, "pipette")
            done = []
            for _ in range(trials):
                lab.pipette.stir("on")
                lab.call("pipette", "switch", role="drain", mode="on")
                lab.estop()
                wait_for(lambda: (st := lab.state("pipette")) is not None and st.data["all_off"] is not None
                         and st.data["all_off"]["confirmed"], 5, "all relays confirmed off")
                done.append(lab.state("pipette").data["all_off"]["ms"])
                lab.reset("pipette")
                lab.call("pipette", "switch", role="drain", mode="off")
        done.sort()
        print(f"relay board (8-channel LCUS, 10 ms between frames): e-stop to every relay confirmed off by its "
              f"read-back, {len(done)} trials: p50 {statistics.median(done):.1f} ms, "
              f"p99 {done[min(len(done) - 1, int(0.99 * len(done)))]:.1f} ms, max {done[-1]:.1f} ms (goal <= 100 ms)")
    finally:
        procs.stop_all()


if __name__ == "__main__":
    sys.exit(main())
