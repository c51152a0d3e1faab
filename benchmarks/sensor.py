"""Sensor figures: readings per second through the pty per sensor, and how noisy a reading is beside
how far apart neighbouring formulations are (so the optimiser's benchmark knows what is distinguishable).

    .venv/bin/python benchmarks/sensor.py --seconds 5

1. Throughput: each simulated sensor on a real pty, its driver reading it, simulated time x1000 and the
   shortest integration, so the figure is the pipe's capacity (the real parts are slower: the GY-33
   sends ~10 readings/s, the AS7341 bridge one per integration, ~281 ms by default).
2. Noise: 30 repeated AS7341 readings of the published target 4/3/4/2 (100 uL units), each normalised
   by a 10-reading blank, through the bench's optical model; per-channel SD, and the Frechet distance of
   single and 5-averaged readings from their mean, beside the noise-free distance from every feasible
   formulation to its nearest neighbour in the 435-point space.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rainbot.optimiser.objectives import frechet, frechet_many_same_grid, spectrum_curve
from rainbot.optimiser.space import Space
from rainbot.services.bench.clock import Clock
from rainbot.services.bench.gy33_sim import Gy33Sim
from rainbot.services.bench.optics import WL, Optics, SimSensor, as7341_responses, load_optics, tcs34725_responses
from rainbot.services.bench.sensor_sim import REF_GAIN, REF_T_MS
from rainbot.services.sensor.as7341_bridge import As7341Bridge
from rainbot.services.sensor.bridge_protocol import WAVELENGTHS
from rainbot.services.sensor.gy33 import Gy33

LIQUIDS = ("red", "yellow", "blue", "water")
DYES = {"red": ("red", 1.0), "yellow": ("yellow", 1.0), "blue": ("blue", 1.0), "water": ("water", 0.0)}
UNIT_UL = 100.0


def _rate(driver, seconds: float) -> float:
    got: list[float] = []
    driver.on_reading = lambda r: got.append(time.perf_counter())
    driver.open()
    try:
        driver.stream(True)
        time.sleep(seconds)
        driver.stream(False)
    finally:
        driver.close()
    return (len(got) - 1) / (got[-1] - got[0]) if len(got) > 1 else 0.0


def throughput(seconds: float, tmp: Path) -> dict[str, float]:
    from rainbot.services.bench.sensor_sim import As7341BridgeSim
    from rainbot.services.bench.simconfig import example_deck
    from rainbot.services.bench.world import World
    from rainbot.shared.deck import load_deck

    o = Optics(load_optics())
    clock = Clock(1000)
    world = World(load_deck(example_deck()), clock)
    gy = Gy33Sim(tmp / "gy33", lambda: o.transmission({"water": 1000}, DYES),
                 SimSensor(o, tcs34725_responses(), np.random.default_rng(0)), clock, min_period_s=0.0)
    bridge = As7341BridgeSim(tmp / "as7341", world, o, min_period_s=0.0)
    bridge.atime, bridge.astep = 0, 0  # 2.8 us integration: the line rate is the limit
    try:
        drv = Gy33(str(tmp / "gy33"), integration_ms=2.4)
        rates = {"gy33 (UART frames)": _rate(drv, seconds)}
        rates["as7341 bridge (text lines)"] = _rate(As7341Bridge(str(tmp / "as7341")), seconds)
    finally:
        gy.close()
        bridge.close()
    return rates


def noise(seed: int = 0) -> dict[str, float]:
    o = Optics(load_optics())
    s = SimSensor(o, as7341_responses(), np.random.default_rng(seed))

    def read(trans: np.ndarray) -> np.ndarray:
        return s.counts(trans, REF_T_MS, REF_GAIN, 65535, REF_T_MS, REF_GAIN)[:8]

    dark = np.mean([s.counts(None, REF_T_MS, REF_GAIN, 65535, REF_T_MS, REF_GAIN)[:8] for _ in range(10)], axis=0)
    blank = np.mean([read(np.ones_like(WL)) for _ in range(10)], axis=0) - dark
    exact_blank = s.expected(np.ones_like(WL))[:8]

    def trans(f) -> np.ndarray:
        return o.transmission({q: u * UNIT_UL for q, u in zip(LIQUIDS, f, strict=True)}, DYES)

    target = (4, 3, 4, 2)
    reps = np.array([np.clip((read(trans(target)) - dark) / blank, 0, 1) for _ in range(30)])
    mean = reps.mean(axis=0)
    curve = lambda v: spectrum_curve(WAVELENGTHS, v)  # noqa: E731
    d1 = [frechet(curve(r), curve(mean)) for r in reps]
    d5 = [frechet(curve(reps[i:i + 5].mean(axis=0)), curve(mean)) for i in range(0, 30, 5)]
    space = Space.load()
    spectra = np.array([np.clip(s.expected(trans(p))[:8] / exact_blank, 0, 1) for p in space.points])
    nearest, twins = [], 0
    for i in range(len(space)):
        d = frechet_many_same_grid(spectra, spectra[i])
        d[i] = np.inf
        twins += bool((d < 1e-9).any())  # the same proportions (2/2/2/2 is 1/1/1/1): optically identical
        nearest.append(d[d >= 1e-9].min())
    ti = space.index[target]
    dt = frechet_many_same_grid(spectra, spectra[ti])
    dt[ti] = np.inf
    return {"channel_sd_median": float(np.median(reps.std(axis=0, ddof=1))),
            "channel_sd_max": float(reps.std(axis=0, ddof=1).max()),
            "frechet_single_median": float(np.median(d1)), "frechet_single_p95": float(np.percentile(d1, 95)),
            "frechet_avg5_median": float(np.median(d5)),
            "target_nearest": float(dt.min()),
            "nearest_median": float(np.median(nearest)), "nearest_p5": float(np.percentile(nearest, 5)),
            "nearest_min": float(np.min(nearest)), "twins": twins, "points": len(space)}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="rainbot-sensor-bench-"))
    for name, r in throughput(a.seconds, tmp).items():
        print(f"{name}: {r:.0f} readings/s through the pty")
    n = noise()
    print(f"AS7341 noise, 30 readings of 4/3/4/2: per-channel SD of the normalised spectrum median "
          f"{n['channel_sd_median']:.4f}, max {n['channel_sd_max']:.4f}")
    print(f"  Frechet distance from their mean: single reading median {n['frechet_single_median']:.4f} "
          f"(p95 {n['frechet_single_p95']:.4f}); mean of 5 median {n['frechet_avg5_median']:.4f}")
    print(f"  noise-free distance to the nearest other formulation: from 4/3/4/2 {n['target_nearest']:.4f}; "
          f"over the space median {n['nearest_median']:.4f}, p5 {n['nearest_p5']:.4f}, min {n['nearest_min']:.4f}")
    print(f"  {n['twins']} of {n['points']} formulations have an optical twin (the same proportions, e.g. 2/2/2/2 "
          "and 1/1/1/1): no sensor can tell them apart")
    return 0


if __name__ == "__main__":
    sys.exit(main())
