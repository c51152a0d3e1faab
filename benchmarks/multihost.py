"""A secured bench across three hosts (network namespaces: tests/support/netns.py; needs root).

1. E-stop from "remote" through the TLS router to the last actuator's ack on "pi" (gantry and pipette,
   idle), as the operator's client measures it; reset between trials. Goal p99 <= 10 ms, as on loopback.
2. The dead-man: a run's lease held on "lab", the gantry mid-move on "pi", pi's link cut: the time from
   the cut to the simulated printer's M112 (its own wall-clock stamp). Goal <= the dead-man time + 100 ms.

    sudo .venv/bin/python benchmarks/multihost.py --trials 200 --cuts 10
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.conftest import wait_for
from tests.support.netns import Lan, connect, secured_bench, why_not

DEVICES = ("gantry", "pipette")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--cuts", type=int, default=10)
    ap.add_argument("--deadman", type=float, default=1.0)
    a = ap.parse_args()
    why = why_not()
    if why:
        print(f"cannot run: {why}")
        return 2
    net = Lan(Path(tempfile.mkdtemp()))
    try:
        b = secured_bench(net, deadman_s=a.deadman, devices=DEVICES, speed=10.0)
        op = b.op
        lat: list[float] = []
        for _ in range(a.trials):
            r = op.ask("estop")
            lat.append(max(r["latency_ms"][d] for d in DEVICES) if r["ok"] else float("inf"))
            for d in DEVICES:
                op.ask("call", service=d, verb="reset")
        print(f"e-stop remote -> TLS router -> last ack on pi, {a.trials} trials: p50 {np.percentile(lat, 50):.2f} ms, "
              f"p99 {np.percentile(lat, 99):.2f} ms, max {max(lat):.2f} ms")


        driver = connect(net, "lab", b.sec / "as-operator.toml", "driver")
        dm: list[float] = []
        for i in range(a.cuts):
            driver.ask("hold", run_id=f"bench-{i}")
            op.ask("call", service="gantry", verb="home")
            op.ask("call", background=True, service="gantry", verb="move_to",
                   args={"x": 420, "y": 420, "z": 500, "speed": 5})
            wait_for(lambda: (op.ask("state", service="gantry")["state"] or {}).get("data", {}).get("moving"), 20,
                     "the gantry moving")
            cut_at = time.time()
            net.cut("pi")
            time.sleep(a.deadman + 1.5)
            net.mend("pi")
            wait_for(lambda: set(DEVICES) <= set(op.ask("alive")["alive"]), 20, "pi back on the router")
            truth = op.ask("call", service="bench", verb="truth")["result"]
            dm.append((truth["printer_shutdown_at"] or float("inf")) - cut_at)
            why_latched = op.ask("state", service="gantry")["state"]["latched_why"]
            print(f"  cut {i + 1}: M112 after {dm[-1] * 1000:.0f} ms ({why_latched})")
            driver.ask("release")
            for d in DEVICES:
                op.ask("call", service=d, verb="reset")
        ms = [x * 1000 for x in dm]
        print(f"dead-man ({a.deadman:g} s): pi's link cut -> printer M112, {a.cuts} cuts: "
              f"p50 {np.percentile(ms, 50):.0f} ms, max {max(ms):.0f} ms (goal <= {a.deadman * 1000 + 100:.0f} ms)")
    finally:
        net.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
