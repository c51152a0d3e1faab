"""The live twin: draw latency, log throughput, and its CPU and memory during the demo.

- latency: gantry states at 25 Hz plus a sensor streaming at 20 Hz, published through a loopback router
  to a serving twin; the twin keeps, per gantry state, the time from the router's timestamp on the
  sample (its publication) to the scene's log call, and reports p50/p99 in its state.
- throughput: one publisher puts gantry states at a fixed rate for --seconds; published against what
  the twin's log holds afterwards (read back from the files), for each rate.
- demo: `rainbot-svc demo` with the twin; the twin's and its rerun server's CPU (% of one core) and
  RSS, sampled every second with psutil.
- browser (--browser): the same 25 Hz states and 20 Hz sensor, and after 5 s Rerun's web viewer opened
  in the distribution's headless Chromium (software WebGL); every 0.5 s the viewer's own state
  (tests/support/viewer.py): how far the newest data it has taken in is behind now (the timeline is the
  router's wall time), and whether its cursor is at that newest data.

    .venv/bin/python benchmarks/twin.py               # all three
    .venv/bin/python benchmarks/twin.py --skip-demo
    .venv/bin/python benchmarks/twin.py --browser     # the viewer in Chromium only
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("RERUN_ANALYTICS", "0")

import msgpack
import psutil
import zenoh
from rainbot.lab import Lab
from rainbot.services.bench.simconfig import sim_config
from rainbot.services.twin.buslog import LogReader

from rainbot.up import free_port, port_open
from tests.conftest import wait_for


def state(i: int, t: float) -> bytes:
    return msgpack.packb({"v": 1, "ts": "x", "service": "gantry", "seq": i, "actuator": True, "estopped": False,
                          "busy": True, "fault": None, "latched_why": None,
                          "data": {"position": [100 + 50 * (t % 2), 200.0, 300.0], "target": [150, 200, 300],
                                   "homed_axes": "xyz", "moving": True}})


def reading(i: int) -> bytes:
    return msgpack.packb({"v": 1, "ts": "x", "sensor": "as7341", "seq": i,
                          "channels": ["f1", "f2", "f3", "f4", "f5", "f6", "f7", "f8", "clear", "nir"],
                          "counts": [1000 + i % 50] * 10, "saturated": []})


class Bench:
    """A router and a twin (serving), as the demo runs them."""

    def __init__(self, tmp: Path, serve: bool = True) -> None:
        port = free_port()
        self.cfg = sim_config(tmp / "run", router_port=port, services=[])
        self.path = tmp / "bench.toml"
        self.cfg.save(self.path)
        self.out = tmp / "twin"
        env = dict(os.environ, RERUN_ANALYTICS="0")
        self.procs = [subprocess.Popen([sys.executable, "-m", "rainbot", "router", "-c", str(self.path)],
                                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
        wait_for(port_open(f"tcp/127.0.0.1:{port}"), 10, "router")
        args = ["--grpc-port", str(free_port()), "--web-port", str(free_port())] if serve else ["--no-serve"]
        self.procs.append(subprocess.Popen([sys.executable, "-m", "rainbot", "twin", "-c", str(self.path), "--out",
                                            str(self.out), *args], stdout=subprocess.DEVNULL,
                                           stderr=subprocess.DEVNULL, env=env))
        self.lab = Lab.connect(self.cfg)
        wait_for(lambda: "twin" in self.lab.alive(), 60, "twin")

    def close(self) -> None:
        self.lab.close()
        for p in reversed(self.procs):
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def latency(tmp: Path, seconds: float) -> dict:
    b = Bench(tmp)
    try:
        pub_state = b.lab.session.declare_publisher("rainbot/bench/gantry/state")
        pub_reading = b.lab.session.declare_publisher("rainbot/bench/sensor/reading")
        t0 = time.monotonic()
        i = 0
        while time.monotonic() - t0 < seconds:
            pub_state.put(state(i, time.monotonic() - t0))
            if i % 5 != 4:  # 4 ticks of 5: a 20 Hz sensor beside the 25 Hz states
                pub_reading.put(reading(i))
            i += 1
            time.sleep(max(0.0, t0 + i / 25 - time.monotonic()))
        time.sleep(1.0)
        lag = b.lab.state("twin").data["draw_lag_ms"]
        return {"states": i, **lag}
    finally:
        b.close()


def _publish(b: Bench, stop: threading.Event) -> threading.Thread:
    """Gantry states at 25 Hz and a 20 Hz sensor until `stop`."""
    def run() -> None:
        pub_state = b.lab.session.declare_publisher("rainbot/bench/gantry/state")
        pub_reading = b.lab.session.declare_publisher("rainbot/bench/sensor/reading")
        t0, i = time.monotonic(), 0
        while not stop.is_set():
            pub_state.put(state(i, time.monotonic() - t0))
            if i % 5 != 4:
                pub_reading.put(reading(i))
            i += 1
            time.sleep(max(0.0, t0 + i / 25 - time.monotonic()))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def browser(tmp: Path, seconds: float, size: tuple[int, int]) -> dict:
    from rainbot.services.twin.scene import TIMELINE

    from tests.support.browser import chromium
    from tests.support.viewer import look, open_viewer

    b = Bench(tmp)
    stop = threading.Event()
    th = _publish(b, stop)
    drv = None
    try:
        time.sleep(5.0)  # opened in the middle of a run
        drv = chromium(*size, webgl=True)
        loaded = open_viewer(drv, b.lab.state("twin").data["url"], TIMELINE)
        looks = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            looks.append(look(drv, TIMELINE))
            time.sleep(0.5)
        behind = [s.behind_s for s in looks if s.behind_s is not None]
        live = next((i * 0.5 for i, s in enumerate(looks) if s.behind_s is not None and s.behind_s < 1.0), None)
        last = sorted(behind[len(behind) // 2:])
        return {"loaded_s": loaded, "first_behind_s": behind[0], "to_live_s": live,
                "last_half_p50": statistics.median(last),
                "last_half_p99": last[min(len(last) - 1, int(.99 * len(last)))],
                "following": sum(s.cursor == s.newest for s in looks) / len(looks)}
    finally:
        stop.set()
        th.join(5)
        if drv is not None:
            drv.quit()
        b.close()


def throughput(tmp: Path, rate: int, seconds: float) -> dict:
    b = Bench(tmp, serve=True)
    try:
        pub = b.lab.session.declare_publisher("rainbot/bench/gantry/state",
                                              congestion_control=zenoh.CongestionControl.BLOCK)
        payloads = [state(i, i / rate) for i in range(1000)]
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            burst = max(1, rate // 1000)  # a burst every millisecond
            for _ in range(burst):
                pub.put(payloads[n % 1000])
                n += 1
            left = t0 + n / rate - time.perf_counter()
            if left > 0:
                time.sleep(left)
        achieved = n / (time.perf_counter() - t0)
        wait_for(lambda: getattr(b.lab.state("twin"), "data", {}).get("log_records", -1) >= n, 60,
                 "the twin's log to catch up")
    except AssertionError:
        pass
    finally:
        b.close()
    logged = sum(1 for r in LogReader(b.out / "buslog") if r.key.endswith("/gantry/state"))
    return {"rate": rate, "achieved": achieved, "published": n, "logged": logged, "lost": n - logged}


def demo(tmp: Path) -> dict:
    env = dict(os.environ, RERUN_ANALYTICS="0")
    proc = subprocess.Popen([sys.executable, "-m", "rainbot", "demo", "--out", str(tmp / "demo")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    samples: dict[str, list[tuple[float, float]]] = {"twin": [], "rerun server": []}
    procs: dict[str, psutil.Process] = {}
    t0 = time.monotonic()
    while proc.poll() is None:
        for child in psutil.Process(proc.pid).children(recursive=True):
            try:
                cmd = child.cmdline()
            except psutil.Error:
                continue
            name = ("twin" if "twin" in cmd and "rainbot" in cmd else
                    "rerun server" if cmd and cmd[0].endswith("rerun") and "--serve-web" in cmd else None)
            if name and name not in procs:
                procs[name] = child
                child.cpu_percent(None)
        time.sleep(1.0)
        for name, p in procs.items():
            try:
                samples[name].append((p.cpu_percent(None), p.memory_info().rss / 2**20))
            except psutil.Error:
                pass
    out = {"demo_s": time.monotonic() - t0, "rc": proc.returncode}
    for name, s in samples.items():
        if s:
            cpu = [c for c, _ in s]
            out[name] = {"cpu_mean": statistics.mean(cpu), "cpu_max": max(cpu), "rss_max_mb": max(r for _, r in s)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rates", default="10000,20000,40000")
    ap.add_argument("--skip-demo", action="store_true")
    ap.add_argument("--browser", action="store_true", help="only the viewer in Chromium")
    ap.add_argument("--size", default="1600,1000", help="the browser window, px (a phone: 390,844)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="rainbot-twin-bench-") as d:
        tmp = Path(d)
        if a.browser:
            w, h = (int(v) for v in a.size.split(","))
            r = browser(tmp / "browser", max(a.seconds, 30.0), (w, h))
            live = "never" if r["to_live_s"] is None else f"{r['to_live_s']:.1f} s after"
            print(f"viewer in Chromium {w}x{h}: data shown {r['loaded_s']:.1f} s after opening, then "
                  f"{r['first_behind_s']:.1f} s behind; within 1 s of now: {live}; last half behind p50 "
                  f"{r['last_half_p50']:.2f} s, p99 {r['last_half_p99']:.2f} s; cursor at the newest data in "
                  f"{r['following']:.0%} of looks", flush=True)
            return 0
        lat = latency(tmp / "lat", a.seconds)
        print(f"draw latency, gantry state publication -> log call, 25 Hz + a 20 Hz sensor, {lat['states']} states: "
              f"p50 {lat['p50']} ms, p99 {lat['p99']} ms", flush=True)
        for rate in (int(r) for r in a.rates.split(",")):
            t = throughput(tmp / f"tp{rate}", rate, min(a.seconds, 10.0))
            print(f"log throughput at {rate}/s: achieved {t['achieved']:.0f}/s, published {t['published']}, "
                  f"logged {t['logged']}, lost {t['lost']}", flush=True)
        if not a.skip_demo:
            dm = demo(tmp)
            print(f"demo {dm['demo_s']:.0f} s (exit {dm['rc']}): " + "; ".join(
                f"{k}: CPU mean {v['cpu_mean']:.0f} % of a core (max {v['cpu_max']:.0f} %), RSS max "
                f"{v['rss_max_mb']:.0f} MB" for k, v in dm.items() if isinstance(v, dict)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
