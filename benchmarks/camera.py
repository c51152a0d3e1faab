"""The camera service on the simulated bench (640x480 MJPEG at 10 frames/s, x20 bench time):

1. frames/s it reads and measures, and its CPU (psutil, every second for 20 s) with the gantry at rest;
2. position accuracy against the simulator's truth: the gantry at N random points of the deck (X/Y in
   30-400 mm, Z in 50-300 mm), the camera's measured X/Y at rest against the world's true carriage.

    .venv/bin/python benchmarks/camera.py --points 40
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import psutil
from rainbot.lab import Lab
from rainbot.services.bench.simconfig import sim_config
from rainbot.shared.ports import free_port

from tests.conftest import Procs, wait_for
from tests.test_camera import measured_at_rest
from tests.test_pipette_bench import start_bench


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    port = free_port()
    cfg = sim_config(tmp / "run", router_port=port, services=["gantry", "pipette", "camera"], camera=True)
    path = tmp / "bench.toml"
    cfg.save(path)
    procs = Procs(tmp)
    try:
        procs.router(path, port)
        with Lab.connect(path) as lab:
            start_bench(procs, path, lab, services=("gantry", "camera"))
            camera = next(p for p in procs.procs if "camera" in p.args)
            wait_for(lambda: lab.state("camera").data["camera"] == "ok", 20, "frames")
            lab.gantry.home()  # parked up, out of the markers' way
            cal = subprocess.run([sys.executable, "-m", "rainbot", "camera", "calibrate", "-c", str(path)],
                                 capture_output=True, text=True, timeout=120)
            print(cal.stdout.strip())
            lab.gantry.move_to(215, 215, 200)
            proc = psutil.Process(camera.pid)
            proc.cpu_percent(None)
            f0, t0 = lab.state("camera").data["frames"], time.monotonic()
            cpu = []
            for _ in range(20):
                time.sleep(1.0)
                cpu.append(proc.cpu_percent(None))
            fps = (lab.state("camera").data["frames"] - f0) / (time.monotonic() - t0)
            print(f"camera service at rest, 640x480: {fps:.1f} frames/s read and measured; CPU mean "
                  f"{statistics.mean(cpu):.1f} % of a core (max {max(cpu):.1f} %), RSS "
                  f"{proc.memory_info().rss / 2**20:.0f} MB")
            rng = np.random.default_rng(a.seed)
            errors = []
            for _ in range(a.points):
                x, y = (float(v) for v in rng.uniform(30, 400, 2).round(1))
                z = round(float(rng.uniform(50, 300)), 1)
                measured_at_rest(lab, x, y, z)
                time.sleep(0.15)  # a fresh frame or two at rest
                measured = lab.state("camera").data["measured"]
                true_xy = lab.call("bench", "truth")["position"][:2]
                errors.append(float(np.hypot(measured[0] - true_xy[0], measured[1] - true_xy[1])))
            print(f"position accuracy against the simulator's truth, {a.points} points: mean "
                  f"{statistics.mean(errors):.3f} mm, p95 {np.percentile(errors, 95):.3f} mm, max {max(errors):.3f} mm")
    finally:
        procs.stop_all()
    return 0


if __name__ == "__main__":
    sys.exit(main())
