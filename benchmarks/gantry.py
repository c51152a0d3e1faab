"""Gantry figures: pty throughput, the e-stop's path to the printer (terminal and Moonraker), the
look-ahead bound and its cost in smoothness, the state rate while moving.

    .venv/bin/python benchmarks/gantry.py --lines 5000 --trials 100

1. Lines per second through a real pty with the `ok` handshake (driver <-> simulated klippy, one
   process, M114 and G1 moves alternating).
2. For each driver (klippy's terminal, Moonraker's HTTP API) the gantry service, in its own process,
   busy in a long move and e-stopped N times: the e-stop query's arrival to the halt handed to the
   printer link (the ack's `halt_ms`: M112 written on the terminal; for Moonraker, handed to its e-stop
   thread, which then POSTs), the caller's round trip, and for Moonraker the time until Moonraker
   confirmed the stop (the gantry's state `estop.ms`).
3. Bounded look-ahead: the most motion ever queued in the simulated printer over every move of this
   run (the bench's `printer_max_queued_s`, against gantry.lookahead_s), and the smoothness cost of
   sending moves in pieces: a long move's measured duration against its planned duration.
4. The rate of published gantry states during a long move (goal >= 20 Hz).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rainbot.lab import Lab
from rainbot.services.bench.clock import Clock
from rainbot.services.bench.klipper_pty import KlipperPty
from rainbot.services.bench.klipper_sim import KlipperSim
from rainbot.services.bench.printer_cfg import write_bench_printer
from rainbot.services.bench.simconfig import sim_config
from rainbot.services.gantry.config import GantryConfig
from rainbot.services.gantry.kinematics import plan
from rainbot.services.gantry.klipper import KlipperDriver
from rainbot.shared.errors import EStopped
from rainbot.shared.ports import free_port

from tests.conftest import Procs, start_long_move, wait_for

SCALE = 20.0


def pty_throughput(n: int, tmp: Path) -> float:
    sim = KlipperSim(write_bench_printer(tmp / "cfg"), clock=Clock(1000), position=(0, 0, 505))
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
        sim.close()


def estop_trials(driver: str, trials: int, tmp: Path, scale: float = SCALE) -> dict:
    port = free_port()
    cfg = sim_config(tmp / driver / "run", router_port=port, speed=scale, services=["gantry"],
                     moonraker_port=free_port() if driver == "moonraker" else None)
    path = tmp / driver / "bench.toml"
    cfg.save(path)
    procs = Procs(tmp / driver)
    out: dict = {"halt": [], "rtt": [], "confirmed": []}
    try:
        procs.router(path, port)
        procs.rainbot("bench", "--config", str(path), name="bench")
        with Lab.connect(path) as lab:
            wait_for(lambda: "bench" in lab.alive(), 20, "bench")
            procs.rainbot("gantry", "--config", str(path), name="gantry")
            wait_for(lambda: "gantry" in lab.alive(), 20, "gantry")
            lab.gantry.home()
            out["rate"] = _state_rate(lab)
            out["smooth"] = _smoothness(lab, cfg)
            for i in range(trials):
                # From home (0, 0, 505): the move takes 30 s of simulated time.
                th = start_long_move(lab, 20.0, expected=(EStopped,))
                t0 = time.perf_counter()
                res = lab.estop()
                out["rtt"].append((time.perf_counter() - t0) * 1000)
                ack = res.acks.get("gantry")
                if ack is None or not ack.latched:
                    raise SystemExit(f"{driver} trial {i}: no latched ack from the gantry ({res})")
                out["halt"].append(ack.halt_ms)
                th.join(10)
                if driver == "moonraker":
                    wait_for(lambda: ((st := lab.state("gantry")) is not None and (st.data["estop"] or {}).get("sent")),
                             5, "Moonraker confirmed the stop")
                    out["confirmed"].append(lab.state("gantry").data["estop"]["ms"])
                lab.reset("gantry")
            out["max_queued_s"] = lab.call("bench", "truth")["printer_max_queued_s"]
            out["lookahead_s"] = GantryConfig.of(cfg).lookahead_s
    finally:
        procs.stop_all()
    return out


def _state_rate(lab: Lab) -> float:
    stamps: list[float] = []
    lab.subscribe(lab.keys.state("gantry"), lambda k, d: stamps.append(time.perf_counter())
                  if d.get("data", {}).get("moving") else None)
    lab.gantry.move_to(400, 400, 500, speed=10.0)  # ~57 s of simulated motion = ~2.8 s at x20
    if len(stamps) < 2:
        return 0.0
    return float(1.0 / np.median(np.diff(stamps)))


def _smoothness(lab: Lab, cfg) -> tuple[float, float]:
    """(measured / planned duration) of a long straight move sent in pieces (the call's overhead included),
    its planned seconds, and how many pieces came too late to join the one before (each a stop and start)."""
    lab.gantry.move_to(10, 10, 500, speed=50.0)
    lim = GantryConfig.of(cfg).limits
    mv = plan((10, 10, 500), (420, 420, 500), 0.0, 50.0, lim.max_velocity, lim.max_accel, lim.max_z_velocity,
              lim.max_z_accel)
    late0 = lab.call("bench", "truth")["printer_late_pieces"]
    t0 = time.perf_counter()
    lab.gantry.move_to(420, 420, 500, speed=50.0, direct=True)
    ratio = (time.perf_counter() - t0) * cfg.clock.scale / mv.duration
    return ratio, mv.duration, lab.call("bench", "truth")["printer_late_pieces"] - late0


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else math.nan


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--lines", type=int, default=5000)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--scale", type=float, default=SCALE,
                    help="simulated seconds per wall second: at x20 a millisecond of scheduling delay is 20 ms of "
                         "motion, so the look-ahead figure is closest to a real printer's at a low scale")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="rainbot-gantry-bench-"))
    lps = pty_throughput(a.lines, tmp)
    print(f"pty with ok handshake: {a.lines} lines, {lps:.0f} lines/s")
    for driver in ("klipper", "moonraker"):
        r = estop_trials(driver, a.trials, tmp, a.scale)
        h = r["halt"]
        print(f"[{driver}] e-stop arrival -> halt handed to the printer link, {len(h)} trials: p50 {_pct(h, 50):.3f} "
              f"ms, p99 {_pct(h, 99):.3f} ms, max {max(h):.3f} ms (goal p99 <= 5 ms)")
        rtt = r["rtt"]
        print(f"[{driver}] caller's e-stop round trip: p50 {_pct(rtt, 50):.2f} ms, p99 {_pct(rtt, 99):.2f} ms")
        if r["confirmed"]:
            print(f"[{driver}] Moonraker confirmed the stop after: p50 {_pct(r['confirmed'], 50):.2f} ms, "
                  f"p99 {_pct(r['confirmed'], 99):.2f} ms (off the ack's path)")
        print(f"[{driver}] most motion ever queued in the printer: {r['max_queued_s']:.3f} s "
              f"(gantry.lookahead_s {r['lookahead_s']:g} s)")
        ratio, planned, late = r["smooth"]
        print(f"[{driver}] a {planned:.1f} s straight move sent in pieces took x{ratio:.3f} its planned time "
              f"(call overhead included); pieces too late to join: {late}")
        print(f"[{driver}] gantry state while moving: median {r['rate']:.1f} Hz (goal >= 20 Hz)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
