"""E-stop latency: 3 actuator processes each busy in a long command; time from the e-stop call to the
last confirmation, over N trials (reset between trials). Prints p50/p99 (ms).

    .venv/bin/python benchmarks/estop.py --trials 200
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rainbot.services.bench.simconfig import sim_config
from rainbot.shared.lab import Lab

from rainbot.up import free_port
from tests.conftest import Procs, wait_for


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=200)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    port = free_port()
    cfg = sim_config(tmp / "run", router_port=port)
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
                ths = [threading.Thread(target=lambda n=n: _quiet(lambda: lab.call(n, "spin", seconds=30.0)))
                       for n in names]
                for t in ths:
                    t.start()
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
    return 0


def _quiet(fn):
    try:
        fn()
    except Exception:
        pass


if __name__ == "__main__":
    sys.exit(main())
