"""Relay pulse timing at x1, and the demo's outcome, on an idle machine and with both cores busy.

Pulses: the pipette service (its own process, as on a bench) against the relay board's simulator in
this process at x1 time, each pulse a `switch stirrer seconds` over the bus; the pulse's true length is
the time between its on- and off-frames as the kernel received them (the board's end of the wire), so
the error is measured by what the pipette did not write. Busy: two CPU-bound processes at normal
priority beside it. Reported: |error| p50, p99 and max (ms), and how far the pipette's own measured
on-time is from the board's.

Demo: `rainbot-svc demo` idle, then busy: the exit code, the trials it printed, the best, the wall time.

    .venv/bin/python benchmarks/timing.py --pulses 200 --demos 1
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rainbot.lab import Lab
from rainbot.services.bench.relay_sim import LcusSim
from rainbot.services.bench.simconfig import sim_config
from rainbot.shared.clock import Clock
from rainbot.shared.config import ClockConfig
from rainbot.shared.ports import free_port

from tests.conftest import Procs, wait_for
from tests.support.load import busy_cores

LENGTHS_S = (0.05, 0.1, 0.2, 0.4, 0.6)
STIRRER = 5  # the pipette config's default channel for the stirrer


def pulses(n: int, tmp: Path, priority: int = 50) -> dict[str, list[float]]:
    """`n` stirrer pulses through the pipette service at x1; per pulse the board's and the pipette's errors."""
    edges: list[tuple[bool, float]] = []
    sim = LcusSim(8, lambda state, at: edges.append((state[STIRRER], at)), Clock(1.0))
    port = free_port()
    cfg = sim_config(tmp / "run", router_port=port, services=["pipette"], relay_board="lcus")  # LcusSim's board
    cfg.clock = ClockConfig()  # real time, no shared simulated time: the pulse is as precise as the host
    cfg.section("pipette").port = sim.endpoint
    cfg.section("pipette").realtime_priority = priority
    path = tmp / "bench.toml"
    cfg.save(path)
    procs = Procs(tmp)
    out: dict[str, list[float]] = {"board_ms": [], "pipette_ms": [], "pipette_vs_board_ms": []}
    try:
        procs.router(path, port)
        procs.rainbot("pipette", "--config", str(path), name="pipette")
        with Lab.connect(path) as lab:
            wait_for(lambda: "pipette" in lab.alive(), 30, "the pipette service")
            for k in range(n):
                seconds = LENGTHS_S[k % len(LENGTHS_S)]
                edges.clear()
                lab.pipette.switch("stirrer", "seconds", seconds)
                wait_for(lambda: len(edges) >= 2, 5, "the off-frame")
                (on, t_on), (off, t_off) = edges[0], edges[1]
                assert on and not off, edges
                measured = lab.state("pipette").data["last_actuation"]["actual_s"]
                out["board_ms"].append((t_off - t_on - seconds) * 1000)
                out["pipette_ms"].append((measured - seconds) * 1000)
                out["pipette_vs_board_ms"].append((measured - (t_off - t_on)) * 1000)
        said = [line for line in procs.log("pipette").splitlines() if "pulses timed with" in line]
        out["said"] = said[-1:]  # type: ignore[assignment]
    finally:
        procs.stop_all()
        sim.close()
    return out


def demo(tmp: Path) -> dict[str, object]:
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "rainbot", "demo", "--out", str(tmp / "demo")], capture_output=True,
                       text=True, timeout=1800)
    trials = [line.split()[1:5] for line in r.stdout.splitlines() if line[:5].strip().isdigit()]
    best = next((line for line in r.stdout.splitlines() if line.startswith("best formulation")), "")
    return {"rc": r.returncode, "wall_s": round(time.monotonic() - t0, 1), "trials": trials, "best": best,
            "error": "" if r.returncode == 0 else (r.stdout + r.stderr)[-400:]}


def stats(xs: list[float]) -> str:
    a = np.abs(np.asarray(xs))
    return f"p50 {np.percentile(a, 50):.3f} ms, p99 {np.percentile(a, 99):.3f} ms, max {a.max():.3f} ms"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pulses", type=int, default=200)
    ap.add_argument("--demos", type=int, default=1, help="demo runs idle and busy each (0: none)")
    ap.add_argument("--priority", type=int, default=50, help="the pulse timer's SCHED_FIFO priority (0: normal)")
    ap.add_argument("--json", type=Path, help="also write every figure here")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="rainbot-timing-"))
    results: dict[str, object] = {}
    for load in ("idle", "busy"):
        with busy_cores(0 if load == "idle" else 2):
            p = pulses(a.pulses, tmp / f"pulses-{load}", a.priority)
        results[f"pulses_{load}"] = p
        print(f"x1 pulses, {load}, {a.pulses} pulses of {'/'.join(f'{s:g}' for s in LENGTHS_S)} s "
              f"({p['said'][0].split('with ', 1)[-1] if p['said'] else '?'}):")
        print(f"  error at the board (kernel receive stamps): {stats(p['board_ms'])}")
        print(f"  the pipette's measured on-time against the board's: {stats(p['pipette_vs_board_ms'])}")
    runs: dict[str, list[dict[str, object]]] = {"idle": [], "busy": []}
    for k in range(a.demos):
        for load in ("idle", "busy"):
            with busy_cores(0 if load == "idle" else 2):
                runs[load].append(demo(tmp / f"demo-{load}-{k}"))
            r = runs[load][-1]
            print(f"demo {k + 1} {load}: exit {r['rc']}, {len(r['trials'])} trials, {r['wall_s']} s; {r['best']}"
                  + (f"\n  {r['error']}" if r["rc"] else ""))
    if a.demos:
        idle, busy = runs["idle"], runs["busy"]
        ok = {load: sum(r["rc"] == 0 for r in rs) for load, rs in runs.items()}
        same = sum(r["trials"] == idle[0]["trials"] for r in idle + busy if r["rc"] == 0)
        ratio = np.median([r["wall_s"] for r in busy]) / np.median([r["wall_s"] for r in idle])
        print(f"demo: {ok['idle']}/{len(idle)} idle and {ok['busy']}/{len(busy)} busy succeeded; {same} of "
              f"{ok['idle'] + ok['busy']} printed the first idle run's trials; busy/idle wall time {ratio:.2f}")
        results["demos"] = runs
    if a.json:
        a.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
