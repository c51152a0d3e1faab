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
from rainbot.shared.messages import raw_decode
from rainbot.shared.ports import free_port, port_open

from benchmarks.console import pct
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


def tab_mb(drv) -> dict[str, float]:
    """Chromium's memory by kind of process (MB of RSS): the page's renderer (the tab: the viewer's Wasm heap is
    in it) and the GPU process (software WebGL renders there)."""
    out: dict[str, float] = {}
    for p in psutil.Process(drv.service.process.pid).children(recursive=True):
        try:
            kind = next((a.split("=", 1)[1] for a in p.cmdline() if a.startswith("--type=")), "browser")
            out[kind] = out.get(kind, 0.0) + p.memory_info().rss / 2**20
        except psutil.Error:
            continue
    return out


def browser(tmp: Path, seconds: float, size: tuple[int, int], phone: bool = False,
            memory_log: Path | None = None, late: float = 5.0) -> dict:
    from rainbot.services.twin.scene import TIMELINE
    from selenium.common.exceptions import TimeoutException

    from tests.support.browser import chromium
    from tests.support.viewer import look, open_viewer

    b = Bench(tmp)
    stop = threading.Event()
    th = _publish(b, stop)
    drv = None
    try:
        time.sleep(late)  # opened in the middle of a run
        drv = chromium(*size, webgl=True)
        loaded = open_viewer(drv, b.lab.state("twin").data["phone_url" if phone else "url"], TIMELINE)
        looks, memory = [], []
        t0 = time.monotonic()
        stalls = 0
        while time.monotonic() - t0 < seconds:
            try:
                looks.append(look(drv, TIMELINE))
            except TimeoutException:  # the page did not answer for a minute: counted, and the run goes on
                stalls += 1
                continue
            if len(looks) % 20 == 1:  # every 10 s
                memory.append((time.monotonic() - t0, tab_mb(drv)))
                if memory_log is not None:
                    with memory_log.open("a") as f:  # a long run's figures kept as they come
                        f.write(f"{memory[-1][0]:.0f} {memory[-1][1].get('renderer', 0):.0f} "
                                f"{memory[-1][1].get('gpu-process', 0):.0f} {looks[-1].behind_s}\n")
            time.sleep(0.5)
        behind = [s.behind_s for s in looks if s.behind_s is not None]
        live = next((i * 0.5 for i, s in enumerate(looks) if s.behind_s is not None and s.behind_s < 1.0), None)
        last = behind[len(behind) // 2:]
        return {"loaded_s": loaded, "first_behind_s": behind[0], "to_live_s": live,
                "last_half_p50": statistics.median(last), "last_half_p99": pct(last, .99),
                "following": sum(s.cursor == s.newest for s in looks) / len(looks),
                "tab_mb_first": memory[0][1].get("renderer", 0.0), "tab_mb_max": max(m.get("renderer", 0.0)
                                                                                    for _, m in memory),
                "gpu_mb_max": max(m.get("gpu-process", 0.0) for _, m in memory), "stalls": stalls}
    finally:
        stop.set()
        th.join(5)
        if drv is not None:
            drv.quit()
        b.close()


def bench_browser(tmp: Path, size: tuple[int, int], phone: bool = False, late: float = 10.0,
                  deck: str | None = None) -> dict:
    """The issue's try: `up --sim`, `run ryb-poc`, the viewer opened `late` s into the run. Each motion's completion
    (the gantry's state saying it stopped, as this process receives it) against the first look of the viewer
    holding data from then on (looks every 0.1 s): how long a finished move takes to appear."""
    from rainbot.services.twin.scene import TIMELINE

    from tests.support.browser import chromium
    from tests.support.viewer import look, open_viewer

    env = dict(os.environ, RERUN_ANALYTICS="0")
    port = free_port()
    # x20: the speed this benchmark's figures in docs/benchmarks.md were measured at (at the simulator's own x80
    # the run is over before a viewer opened 10 s in has caught up, and there is nothing left to follow)
    up = subprocess.Popen([sys.executable, "-m", "rainbot", "up", "--sim", "--no-console", "--port", str(port),
                           "--run-dir", str(tmp / "sim"), "--speed", "20", *(["--deck", deck] if deck else [])],
                          stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    procs, drv = [up], None
    try:
        for line in up.stdout:  # type: ignore[union-attr]
            if line.startswith("Ctrl-C"):  # the bench is up
                break
        cfg = tmp / "sim" / "bench.toml"
        lab = Lab.connect(cfg)
        served = lab.state("twin").data
        stopped: list[float] = []
        was = {"moving": False}

        def on_state(sample: zenoh.Sample) -> None:
            moving = bool(raw_decode(sample.payload.to_bytes(), str(sample.encoding))["data"].get("moving"))
            if was["moving"] and not moving:
                stopped.append(time.time())
            was["moving"] = moving

        sub = lab.session.declare_subscriber("rainbot/bench/gantry/state", on_state)
        procs.append(subprocess.Popen([sys.executable, "-m", "rainbot", "run", "ryb-poc", "-c", str(cfg)],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
        time.sleep(late)
        drv = chromium(*size, webgl=True)
        t_open = time.time()
        loaded = open_viewer(drv, served["phone_url" if phone else "url"], TIMELINE)
        looks = []
        while procs[-1].poll() is None and time.time() - t_open < 600:
            looks.append(look(drv, TIMELINE))
            time.sleep(0.1)
        sub.undeclare()
        lab.close()
        shown = [(s.at, s.newest / 1e9) for s in looks if s.newest is not None]
        live = next((s.at for s in looks if s.behind_s is not None and s.behind_s < 1.0), None)
        delays, once_live = [], []
        for t in stopped:
            if t < shown[0][0]:
                continue  # before the viewer had loaded
            seen_at = next((at for at, newest in shown if newest >= t - 0.05), None)  # the stop, +-1 sample
            if seen_at is not None:
                delays.append(seen_at - t)
                if live is not None and t >= live:
                    once_live.append(seen_at - t)
        return {"loaded_s": loaded, "to_live_s": None if live is None else live - t_open,
                "motions": len(delays), "p50": statistics.median(delays) if delays else None,
                "p99": pct(delays, .99) if delays else None, "live_motions": len(once_live),
                "live_p50": statistics.median(once_live) if once_live else None,
                "live_p99": pct(once_live, .99) if once_live else None,
                "following": sum(s.cursor == s.newest for s in looks) / max(1, len(looks)),
                "tab_mb_max": tab_mb(drv).get("renderer", 0.0), "run_rc": procs[-1].returncode}
    finally:
        if drv is not None:
            drv.quit()
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()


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
    ap.add_argument("--phone", action="store_true", help="with --browser: the twin's phone layout")
    ap.add_argument("--bench", action="store_true", help="with --browser: a whole simulated bench and a run")
    ap.add_argument("--late", type=float, help="with --browser: open the viewer this many seconds in (default: 5; "
                    "with --bench 10 s into the run)")
    ap.add_argument("--deck", help="with --bench: the simulated bench's deck (default: the shipped example)")
    ap.add_argument("--memory-log", help="with --browser: append the tab's memory every 10 s to this file")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="rainbot-twin-bench-") as d:
        tmp = Path(d)
        if a.browser:
            w, h = (int(v) for v in a.size.split(","))
            layout = "phone layout" if a.phone else "desktop layout"
            if a.bench:
                r = bench_browser(tmp / "bench", (w, h), a.phone, a.late or 10.0, a.deck)
                live = "never" if r["to_live_s"] is None else f"{r['to_live_s']:.1f} s after opening"
                print(f"up --sim + run ryb-poc, viewer in Chromium {w}x{h} ({layout}) opened {a.late or 10:.0f} s "
                      f"in: data shown {r['loaded_s']:.1f} s after opening, within 1 s of now {live}; "
                      f"{r['motions']} motions' "
                      f"completion to the viewer: p50 {r['p50']:.2f} s, p99 {r['p99']:.2f} s (the {r['live_motions']} "
                      f"after it was first live: p50 {r['live_p50'] or 0:.2f} s, p99 {r['live_p99'] or 0:.2f} s); "
                      f"cursor at the newest "
                      f"data in {r['following']:.0%} of looks; tab {r['tab_mb_max']:.0f} MB (run exit "
                      f"{r['run_rc']})", flush=True)
                return 0
            r = browser(tmp / "browser", max(a.seconds, 30.0), (w, h), a.phone,
                        Path(a.memory_log) if a.memory_log else None, a.late or 5.0)
            live = "never" if r["to_live_s"] is None else f"{r['to_live_s']:.1f} s after"
            print(f"viewer in Chromium {w}x{h} ({layout}) opened {a.late or 5:.0f} s in, {a.seconds:.0f} s: data "
                  f"shown {r['loaded_s']:.1f} s after opening, then {r['first_behind_s']:.1f} s behind; within 1 s of "
                  f"now: {live}; last half "
                  f"behind p50 {r['last_half_p50']:.2f} s, p99 {r['last_half_p99']:.2f} s; cursor at the newest "
                  f"data in {r['following']:.0%} of looks; tab {r['tab_mb_first']:.0f} MB at first, at most "
                  f"{r['tab_mb_max']:.0f} MB (GPU process at most {r['gpu_mb_max']:.0f} MB); {r['stalls']} looks "
                  "unanswered for a minute", flush=True)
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
