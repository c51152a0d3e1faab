"""The browser console in headless Chromium on a simulated bench (x20 time), loopback.

- press to acks shown: E-STOP pressed in the page (a pointerdown on the button) while the gantry is in a
  long move, the pipette's stirrer relay is timed on and the sensor streams; the page's own clock from
  the press to the acknowledgements drawn (performance.now()). Reset and home between presses.
- state to DOM: for every gantry state the page draws while the gantry moves, the time from the
  state's own timestamp (the gantry's clock, this machine) to the page's update (Date.now()).

    .venv/bin/python benchmarks/console.py --trials 100
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("RERUN_ANALYTICS", "0")

from rainbot.services.bench.harness import simulated_bench
from rainbot.services.bench.simconfig import sim_config
from rainbot.shared.ports import free_port

from rainbot.up import start_console
from tests.conftest import wait_for

PRESS = "document.getElementById('estop').dispatchEvent(new PointerEvent('pointerdown', {bubbles: true}))"


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def browser():
    from selenium import webdriver

    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
        opts.add_argument(arg)
    return webdriver.Chrome(service=webdriver.ChromeService(shutil.which("chromedriver")), options=opts)


def quiet(fn) -> None:
    try:
        fn()
    except Exception:
        pass


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=100)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="rainbot-console-bench-") as d:
        cfg = sim_config(Path(d) / "run", router_port=free_port(), speed=20.0)
        with simulated_bench(cfg, Path(d)) as (sup, lab, _path):
            url = start_console(sup, lab)
            drv = browser()
            try:
                drv.get(url)
                wait_for(lambda: drv.execute_script("return rb.connected"), 20, "the page connected")
                for k in range(a.trials):
                    for name in lab.latched():
                        lab.reset(name)
                    lab.gantry.home()
                    mover = threading.Thread(target=lambda: quiet(lambda: lab.gantry.move_to(400, 400, 450,
                                                                                           speed=10)), daemon=True)
                    mover.start()
                    wait_for(lambda: lab.state("gantry").data["moving"], 10, "moving")
                    threading.Thread(target=lambda: quiet(lambda: lab.pipette.switch("stirrer", "seconds", 20.0)),
                                     daemon=True).start()
                    time.sleep(0.3)
                    n = len(drv.execute_script("return rb.estopMs"))
                    drv.execute_script(PRESS)
                    wait_for(lambda n=n: len(drv.execute_script("return rb.estopMs")) > n, 10, "acks shown")
                    mover.join(timeout=10)
                    print(f"press {k + 1}: {drv.execute_script('return rb.estopMs')[-1]:.1f} ms", flush=True)
                press = drv.execute_script("return rb.estopMs")
                dom = drv.execute_script("return rb.domMs")
            finally:
                drv.quit()
    print(f"press to acks shown, {len(press)} presses: p50 {pct(press, 0.5):.1f} ms, p99 {pct(press, 0.99):.1f} ms, "
          f"max {max(press):.1f} ms")
    print(f"gantry state to the page's update, {len(dom)} states: p50 {statistics.median(dom):.0f} ms, "
          f"p99 {pct(dom, 0.99):.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
