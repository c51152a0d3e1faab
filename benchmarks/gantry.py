"""Gantry figures: Klipper pty throughput, e-stop arrival -> M112 written, state rate while moving.

    .venv/bin/python benchmarks/gantry.py --lines 5000 --trials 100

1. Lines per second through a real pty with the `ok` handshake (driver <-> Klipper simulator, one
   process, M114 and G1 moves alternating).
2. The gantry service (its own process) busy in a long move; the e-stop query's arrival to `M112`
   written on the port is the ack's `halt_ms` (timed inside the service around `halt()`); the
   caller's round trip is reported beside it. Each trial: home, start a long move, e-stop, reset.
3. The rate of published gantry states during a long move (goal >= 20 Hz).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rainbot.services.bench.clock import Clock
from rainbot.services.bench.klipper_sim import KlipperPty, KlipperSim
from rainbot.services.bench.simconfig import sim_config
from rainbot.services.gantry.klipper import KlipperDriver
from rainbot.shared.lab import Lab

from rainbot.up import free_port, port_open
from tests.conftest import Procs, wait_for


def pty_throughput(n: int, tmp: Path) -> float:
    sim = KlipperSim(clock=Clock(1000))
    pty = KlipperPty(sim, tmp / "printer-bench")
    d = KlipperDriver(str(tmp / "printer-bench"))
    d.open()
    try:
        d.run(["G28"], 30)
        lines = [("M114" if i % 2 else f"G1 X{i % 400 + 1} F60000") for i in range(n)]
        t0 = time.perf_counter()
        d.run(lines, 30)
        return n / (time.perf_counter() - t0)
    finally:
        d.close()
        pty.close()


def estop_and_state_rate(trials: int, tmp: Path) -> tuple[list[float], list[float], float]:
    port = free_port()
    cfg = sim_config(tmp / "run", router_port=port, time_scale=20.0, services=["gantry"])
    path = tmp / "bench.toml"
    cfg.save(path)
    procs = Procs(tmp)
    halt, rtt = [], []
    try:
        procs.rainbot("router", "--config", str(path), name="router")
        wait_for(port_open(f"tcp/127.0.0.1:{port}"), 10, "router")
        procs.rainbot("bench", "--config", str(path), name="bench")
        with Lab.connect(path) as lab:
            wait_for(lambda: "bench" in lab.alive(), 20, "bench")
            procs.rainbot("gantry", "--config", str(path), name="gantry")
            wait_for(lambda: "gantry" in lab.alive(), 20, "gantry")
            lab.gantry.home()
            rate = _state_rate(lab)
            for i in range(trials):
                lab.gantry.home()
                far = 420.0 if i % 2 == 0 else 10.0
                th = threading.Thread(target=_quiet, args=(lambda f=far: lab.gantry.move_to(f, f, 500, speed=20.0),))
                th.start()
                wait_for(lambda: (st := lab.state("gantry")) is not None and st.data["moving"], 5, "moving")
                t0 = time.perf_counter()
                res = lab.estop()
                rtt.append((time.perf_counter() - t0) * 1000)
                ack = res.acks.get("gantry")
                if ack is None or not ack.latched:
                    raise SystemExit(f"trial {i}: no latched ack from the gantry ({res})")
                halt.append(ack.halt_ms)
                th.join(10)
                lab.reset("gantry")
    finally:
        procs.stop_all()
    return halt, rtt, rate


def _state_rate(lab: Lab) -> float:
    stamps: list[float] = []
    lab.subscribe(lab.keys.state("gantry"), lambda k, d: stamps.append(time.perf_counter())
                  if d.get("data", {}).get("moving") else None)
    lab.gantry.move_to(400, 400, 500, speed=10.0)  # ~57 s of simulated motion = ~2.8 s at x20
    if len(stamps) < 2:
        return 0.0
    gaps = np.diff(stamps)
    return float(1.0 / np.median(gaps))


def _quiet(fn) -> None:
    try:
        fn()
    except Exception:
        pass


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--lines", type=int, default=5000)
    ap.add_argument("--trials", type=int, default=100)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="rainbot-gantry-bench-"))
    lps = pty_throughput(a.lines, tmp)
    print(f"pty with ok handshake: {a.lines} lines, {lps:.0f} lines/s")
    halt, rtt, rate = estop_and_state_rate(a.trials, tmp)
    print(f"e-stop arrival -> M112 written, {len(halt)} trials: p50 {_pct(halt, 50):.3f} ms, "
          f"p99 {_pct(halt, 99):.3f} ms, max {max(halt):.3f} ms (goal p99 <= 5 ms)")
    print(f"caller's e-stop round trip: p50 {_pct(rtt, 50):.2f} ms, p99 {_pct(rtt, 99):.2f} ms")
    print(f"gantry state while moving: median {rate:.1f} Hz (goal >= 20 Hz)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
