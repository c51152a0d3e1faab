"""CEID optimiser benchmark: simulated campaigns on eleven physics variants, every strategy on the same targets.

    .venv/bin/pip install -e '.[bench]'         # Optuna, for the library baseline
    .venv/bin/python benchmarks/optimizer.py --targets 200 --out docs

Physics variants (measurements carry the simulated AS7341's noise: shot, read and dark, 5 readings
averaged, normalised by a blank):
- `bench`: the simulated bench's optics (Beer-Lambert dyes, LED, channel responses), as the bus demo sees it.
- `nonlinear`: what the physics-informed surrogate does not assume: scattering that grows with the dye
  load and falls with wavelength, 3 % stray light, and a detector that saturates (counts compress
  towards full scale), so absorbance is no longer additive in the dye fractions.
Six more, each written to break one assumption of the model (the optimiser was not tuned to any):
- `interacting`: yellow and blue form a complex absorbing at 470 nm in proportion to f_yellow * f_blue,
  while each loses a third of its own band to it: a band is not the sum of its parts.
- `shifted`: the chip's channels 9 nm redder and 30 % wider than the datasheet's (another filter lot).
- `drift`: the LED dims 0.3 % per measurement as it warms; the blank is the one taken at the start.
- `aggregating`: red aggregates as it concentrates: its absorbance grows as A / (1 + A) of the linear one.
- `stocks`: the stocks are not what their labels say: yellow 35 % weaker, blue 25 % stronger.
- `fluorescent`: red re-emits a quarter of the light it absorbs at 500-560 nm as a band at 615 nm.
Three more, written after the learned forward model, to be harsher than any above:
- `foreign`: a bench described independently of ours: other dyes (two or three bands each, about
  twice as strong), a warm LED, filters with wide (Lorentzian) tails that pass a 3 % leak of light from
  everywhere, twice the read noise: every channel mixes many wavelengths and has a floor.
- `flicker`: the LED's output wanders 1.5 % (SD) between measurements; the blank is taken once.
- `concentrated`: stocks three times their labelled strength and a dark reference 0.2 % of full scale
  too low: most mixtures are near black in some channel, where a reading is mostly dark error and noise.

Per strategy, over the same targets (drawn from the feasible set; the target's spectrum is measured
once, as a user would): the rate of having evaluated the exact optimum (the target or an optical twin
with the same proportions) by 12, 16 and 24 experiments; the median best-so-far regret (noise-free
distance of the best evaluated formulation to the target); the experiments until within 0.005.
Writes `ceid-benchmark.md` (table) and `ceid-benchmark.png` (regret curves) into --out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rainbot.optimiser.objectives import frechet_many_same_grid, spectral_distance
from rainbot.optimiser.optimiser import WAVELENGTHS, Optimiser
from rainbot.optimiser.space import Space
from rainbot.services.bench.optics import (
    AS7341_CENTERS,
    AS7341_FWHM,
    WL,
    Optics,
    SimSensor,
    as7341_responses,
    gauss,
    load_optics,
)

LIQUIDS = ("red", "yellow", "blue", "water")
DYES = {"red": ("red", 1.0), "yellow": ("yellow", 1.0), "blue": ("blue", 1.0), "water": ("water", 0.0)}
UNIT_UL = 100.0
BUDGET, BATCH, READINGS = 24, 4, 5
CHECKPOINTS = (12, 16, 24)
WITHIN = 0.005
# Early stop (a campaign's stop_noise): before each batch, stop once the model's optimistic bound says no
# candidate left can beat the best by more than this. Evaluated on the ceid (spectra) campaigns.
STOP_NOISE = (0.001, 0.002, 0.005, 0.01)


# ----------------------------------------------------------------- physics variants
class Physics:
    name = "bench"

    def __init__(self, rng: np.random.Generator) -> None:
        self.optics = Optics(load_optics())
        self.sensor = SimSensor(self.optics, as7341_responses(), rng)
        self.full_scale = 65535.0
        self.dark = self.optics.spec.noise.dark_counts  # the dark reference, taken with many readings

    def transmission(self, c: tuple[int, ...]) -> np.ndarray:
        return self.optics.transmission({q: u * UNIT_UL for q, u in zip(LIQUIDS, c, strict=True)}, DYES)

    def signal(self, c: tuple[int, ...] | None) -> np.ndarray:
        """Mean signal per spectral channel at the reference settings (None: the blank)."""
        t = np.ones_like(WL) if c is None else self.transmission(c)
        return self.sensor.expected(t)[:8]

    def begin(self) -> None:
        """A new campaign (a physics that drifts starts again)."""

    def true_spectrum(self, c: tuple[int, ...]) -> np.ndarray:
        return np.clip(self.signal(c) / self.signal(None), 0, 1)

    def measure(self, c: tuple[int, ...]) -> np.ndarray:
        mean = self.signal(c)
        reads = [self.sensor.observe(mean, 1.0, 1.0, self.full_scale) - self.dark for _ in range(READINGS)]
        return np.clip(np.mean(reads, axis=0) / self.signal(None), 0, 1)


class NonlinearPhysics(Physics):
    """Optics the physics surrogate does not share: absorbance is not additive in the dye fractions."""

    name = "nonlinear"
    SCATTER = 1.2  # optical depth of scattering at 550 nm for an all-dye mixture; grows with the load squared
    STRAY = 0.04  # stray light reaching the detector around the vessel
    KNEE = 0.3  # the detector compresses well below full scale
    COMPLEX = 1.5  # absorbance of a red-blue complex at 560 nm, per unit f_red * f_blue

    def transmission(self, c: tuple[int, ...]) -> np.ndarray:
        t = super().transmission(c)
        f = np.asarray(c, dtype=float) / sum(c)
        load = f[:3].sum()
        scatter = np.exp(-self.SCATTER * load**2 * (WL / 550.0) ** -2)
        complex_ = 10.0 ** (-self.COMPLEX * f[0] * f[2] * np.exp(-0.5 * ((WL - 560.0) / 40.0) ** 2))
        return (t * scatter * complex_ + self.STRAY) / (1 + self.STRAY)

    def signal(self, c: tuple[int, ...] | None) -> np.ndarray:
        lin = super().signal(c) / 30000.0  # 1.0 = a blank at the reference settings
        return 30000.0 * self.KNEE * (1 - np.exp(-lin / self.KNEE))  # a saturating detector


def _fractions(c: tuple[int, ...]) -> np.ndarray:
    return np.asarray(c, dtype=float) / max(1, sum(c))


class InteractingPhysics(Physics):
    name = "interacting"
    COMPLEX = 2.0  # absorbance of the yellow-blue complex at 470 nm per unit f_yellow * f_blue

    def transmission(self, c: tuple[int, ...]) -> np.ndarray:
        f = _fractions(c)
        bound = f[1] * f[2]
        own = (self.optics.absorb["yellow"] * f[1] + self.optics.absorb["blue"] * f[2]) * bound / max(f[1] + f[2], 1e-9)
        a = -np.log10(np.maximum(super().transmission(c), 1e-12)) / self.optics.spec.path_cm
        a = a - own / 3 + self.COMPLEX * bound * gauss(470, 60)
        return 10.0 ** (-self.optics.spec.path_cm * np.maximum(a, 0))


class ShiftedPhysics(Physics):
    name = "shifted"

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        responses = as7341_responses()
        responses[:8] = [gauss(ctr + 9, w * 1.3) for ctr, w in zip(AS7341_CENTERS, AS7341_FWHM, strict=True)]
        self.sensor = SimSensor(self.optics, responses, rng)


class DriftPhysics(Physics):
    name = "drift"
    DIM = 0.003  # of the LED's output per measurement

    def begin(self) -> None:
        self.n = 0

    def measure(self, c: tuple[int, ...]) -> np.ndarray:
        self.n = getattr(self, "n", 0) + 1
        mean = self.signal(c) * (1 - self.DIM * self.n)
        reads = [self.sensor.observe(mean, 1.0, 1.0, self.full_scale) - self.dark for _ in range(READINGS)]
        return np.clip(np.mean(reads, axis=0) / self.signal(None), 0, 1)


class AggregatingPhysics(Physics):
    name = "aggregating"

    def transmission(self, c: tuple[int, ...]) -> np.ndarray:
        f = _fractions(c)
        path = self.optics.spec.path_cm
        a_red = self.optics.absorb["red"] * f[0] * path
        t_rest = super().transmission(c) * 10.0 ** a_red  # everything but red, linear
        return t_rest * 10.0 ** (-a_red / (1 + a_red))


class StocksPhysics(Physics):
    name = "stocks"
    STOCKS: ClassVar[dict[str, tuple[str, float]]] = {
        "red": ("red", 1.0), "yellow": ("yellow", 0.65), "blue": ("blue", 1.25), "water": ("water", 0.0)}

    def transmission(self, c: tuple[int, ...]) -> np.ndarray:
        return self.optics.transmission({q: u * UNIT_UL for q, u in zip(LIQUIDS, c, strict=True)}, self.STOCKS)


class FluorescentPhysics(Physics):
    name = "fluorescent"
    YIELD = 0.25

    def signal(self, c: tuple[int, ...] | None) -> np.ndarray:
        base = super().signal(c)
        if c is None:
            return base
        f = _fractions(c)
        red_t = 10.0 ** (-self.optics.spec.path_cm * self.optics.absorb["red"] * f[0])
        absorbed = float(((1 - red_t) * self.optics.led * gauss(530, 60)).sum())
        emitted = self.YIELD * absorbed * gauss(615, 35) / gauss(615, 35).sum()
        return base + (self.sensor.responses[:8] * emitted).sum(axis=1) * self.sensor.k[:8]


class ForeignPhysics(Physics):
    """A bench written from another description than ours: other dyes (two bands each, twice as strong),
    a warm LED, filters with wide tails and a 3 % leak of unfiltered light, twice the read noise."""

    name = "foreign"
    DYES: ClassVar[dict[str, list[tuple[float, float, float]]]] = {  # (centre, fwhm, peak) per band
        "red": [(498, 70, 3.6), (535, 45, 2.4)], "yellow": [(405, 60, 3.0), (450, 50, 2.2)],
        "blue": [(615, 55, 4.2), (665, 40, 2.0), (400, 50, 0.8)]}
    LEAK = 0.03

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        self.absorb = {d: sum(p * gauss(c, w) for c, w, p in bands) for d, bands in self.DYES.items()}
        self.optics.led = 0.25 * gauss(445, 25) + gauss(600, 150) + 0.02
        tails = [1.0 / (1.0 + ((WL - c) / (0.5 * w)) ** 2) for c, w in zip(AS7341_CENTERS, AS7341_FWHM, strict=True)]
        responses = as7341_responses()
        responses[:8] = [t + self.LEAK * t.sum() / len(WL) for t in tails]
        self.sensor = SimSensor(self.optics, responses, rng)
        self.read_noise = 2 * self.optics.spec.noise.read_noise

    def transmission(self, c: tuple[int, ...]) -> np.ndarray:
        f = _fractions(c)
        a = sum(self.absorb[d] * f[i] for i, d in enumerate(("red", "yellow", "blue")))
        return 10.0 ** (-self.optics.spec.path_cm * a)

    def measure(self, c: tuple[int, ...]) -> np.ndarray:
        mean = self.signal(c)
        reads = [self.sensor.observe(mean, 1.0, 1.0, self.full_scale) - self.dark
                 + self.sensor.rng.normal(0, self.read_noise, mean.shape) for _ in range(READINGS)]
        return np.clip(np.mean(reads, axis=0) / self.signal(None), 0, 1)


class FlickerPhysics(Physics):
    """The LED's output wanders 1.5 % (SD) from one measurement to the next; the blank is taken once."""

    name = "flicker"
    SD = 0.015

    def measure(self, c: tuple[int, ...]) -> np.ndarray:
        mean = self.signal(c) * (1 + self.SD * self.sensor.rng.normal())
        reads = [self.sensor.observe(mean, 1.0, 1.0, self.full_scale) - self.dark for _ in range(READINGS)]
        return np.clip(np.mean(reads, axis=0) / self.signal(None), 0, 1)


class ConcentratedPhysics(Physics):
    """Stocks three times as strong as labelled, and a dark reference 0.2 % of full scale too low: most
    mixtures are near black in some channel, where the reading is mostly the dark error and noise."""

    name = "concentrated"
    STOCKS: ClassVar[dict[str, tuple[str, float]]] = {
        "red": ("red", 3.0), "yellow": ("yellow", 3.0), "blue": ("blue", 3.0), "water": ("water", 0.0)}

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        self.dark -= 0.002 * self.full_scale

    def transmission(self, c: tuple[int, ...]) -> np.ndarray:
        return self.optics.transmission({q: u * UNIT_UL for q, u in zip(LIQUIDS, c, strict=True)}, self.STOCKS)


VARIANTS: dict[str, Callable[[np.random.Generator], Physics]] = {
    "bench": Physics, "nonlinear": NonlinearPhysics, "interacting": InteractingPhysics, "shifted": ShiftedPhysics,
    "drift": DriftPhysics, "aggregating": AggregatingPhysics, "stocks": StocksPhysics,
    "fluorescent": FluorescentPhysics, "foreign": ForeignPhysics, "flicker": FlickerPhysics,
    "concentrated": ConcentratedPhysics}


# ----------------------------------------------------------------- strategies
def run_builtin(strategy: str, spectra: bool) -> Callable:
    def run(space: Space, target: np.ndarray, evaluate, seed: int, times: list[float],
            gains: list[tuple[int, float]] | None = None) -> list[tuple[int, ...]]:
        opt = Optimiser(space, strategy, seed=seed, target=target.tolist() if spectra else None)
        order: list[tuple[int, ...]] = []
        while len(order) < BUDGET:
            t0 = time.perf_counter()  # a decision: the stop check (which fits the model) and the batch
            if gains is not None and (gain := opt.optimistic_gain()) is not None:
                gains.append((len(order), gain))  # what a campaign's stop_noise would see before this batch
            batch = opt.ask(min(BATCH, BUDGET - len(order)))
            times.append(time.perf_counter() - t0)
            for c in batch:
                value, spectrum = evaluate(c)
                opt.tell(c, value, spectrum.tolist() if spectra else None)
                order.append(c)
        return order

    return run


def run_optuna(space: Space, target: np.ndarray, evaluate, seed: int, times: list[float],
               gains: list[tuple[int, float]] | None = None) -> list[tuple[int, ...]]:
    """Optuna's TPE on the integer box; infeasible and repeated proposals are told and cost no experiment."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    names = space.names
    lo, hi = space.points.min(axis=0), space.points.max(axis=0)
    study = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=seed, n_startup_trials=8))
    suggest = lambda t: tuple(t.suggest_int(n, int(lo[i]), int(hi[i])) for i, n in enumerate(names))  # noqa: E731
    known: dict[tuple[int, ...], float] = {}
    order: list[tuple[int, ...]] = []
    rng = np.random.default_rng(seed)
    while len(order) < BUDGET:
        for _ in range(200):
            trial = study.ask()
            c = suggest(trial)
            if c not in space.index:
                study.tell(trial, 1.0)  # worse than any distance: TPE learns the constraint
            elif c in known:
                study.tell(trial, known[c])
            else:
                break
        else:  # TPE kept repeating itself: an unseen feasible point instead
            free = [tuple(p) for p in space.points.tolist() if tuple(p) not in known]
            c = free[int(rng.integers(len(free)))]
            study.enqueue_trial(dict(zip(names, c, strict=True)))
            trial = study.ask()
            suggest(trial)
        value, _ = evaluate(c)
        study.tell(trial, value)
        known[c] = value
        order.append(c)
    return order


STRATEGIES: dict[str, Callable] = {
    "ceid (spectra)": run_builtin("ceid", True),
    "ceid (values only)": run_builtin("ceid", False),
    "random": run_builtin("random", False),
    "grid": run_builtin("grid", False),
    "optuna TPE": run_optuna,
}


# ----------------------------------------------------------------- campaigns
@dataclass
class Result:
    found_at: list[int] = field(default_factory=list)  # experiments until the optimum was evaluated (inf: never)
    within_at: list[int] = field(default_factory=list)
    regret: list[list[float]] = field(default_factory=list)  # per campaign, best-so-far after k experiments
    ask_s: list[float] = field(default_factory=list)
    gains: list[list[tuple[int, float]]] = field(default_factory=list)  # per campaign, (experiments done, gain)


def campaign(space: Space, physics: Physics, target_c: tuple[int, ...], strategy: Callable, seed: int,
             true_all: np.ndarray, res: Result) -> None:
    physics.begin()
    target = physics.measure(target_c)  # the user's one measurement of the colour to match
    true_d = frechet_many_same_grid(true_all, true_all[space.index[target_c]])
    best_true = true_d.min()

    def evaluate(c: tuple[int, ...]) -> tuple[float, np.ndarray]:
        s = physics.measure(c)
        return spectral_distance("frechet", WAVELENGTHS, s, target), s

    gains: list[tuple[int, float]] = []
    order = strategy(space, target, evaluate, seed, res.ask_s, gains)
    res.gains.append(gains)
    d = np.array([true_d[space.index[c]] for c in order])
    regret = np.minimum.accumulate(d) - best_true
    hit = np.nonzero(d <= best_true + 1e-12)[0]
    res.found_at.append(int(hit[0]) + 1 if len(hit) else 10**6)
    near = np.nonzero(regret <= WITHIN)[0]
    res.within_at.append(int(near[0]) + 1 if len(near) else 10**6)
    res.regret.append(regret.tolist())


def summarise(res: Result) -> dict[str, float]:
    found = np.array(res.found_at)
    out = {f"found_by_{k}": float((found <= k).mean()) for k in CHECKPOINTS}
    within = np.array(res.within_at)
    out["median_to_within"] = float(np.median(within)) if (within < 10**6).mean() >= 0.5 else float("inf")
    out["within_by_24"] = float((within <= BUDGET).mean())
    reg = np.array(res.regret)
    out["median_regret"] = np.median(reg, axis=0).tolist()
    if any(res.gains):
        out["early_stop"] = {str(noise): early_stop(res, noise) for noise in STOP_NOISE}
    if res.ask_s:
        ms = np.array(res.ask_s) * 1000
        out["ask_ms_p50"], out["ask_ms_p95"], out["ask_ms_max"] = (float(np.percentile(ms, 50)),
                                                                   float(np.percentile(ms, 95)), float(ms.max()))
    return out


def early_stop(res: Result, noise: float) -> dict[str, float]:
    """Campaigns stopped by stop_noise: where they stop, and whether the optimum was evaluated by then."""
    stops = np.array([next((n for n, g in gains if g <= noise), BUDGET) for gains in res.gains])
    found = np.array(res.found_at)
    regret = np.array([r[s - 1] for r, s in zip(res.regret, stops, strict=True)])
    return {"median_stop": float(np.median(stops)), "p90_stop": float(np.percentile(stops, 90)),
            "found_before_stop": float((found <= stops).mean()), "median_regret_at_stop": float(np.median(regret)),
            "p90_regret_at_stop": float(np.percentile(regret, 90))}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--targets", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs")
    ap.add_argument("--strategies", default=",".join(STRATEGIES))
    ap.add_argument("--variants", default=",".join(VARIANTS))
    a = ap.parse_args()
    space = Space.load()
    chosen = [s.strip() for s in a.strategies.split(",")]
    results: dict[str, dict[str, dict]] = {}
    t_start = time.monotonic()
    for vname in [v.strip() for v in a.variants.split(",")]:
        make = VARIANTS[vname]
        rng = np.random.default_rng([a.seed, 1])
        physics = make(rng)
        true_all = np.array([physics.true_spectrum(tuple(p)) for p in space.points.tolist()])
        targets = [tuple(space.points[i].tolist()) for i in
                   np.random.default_rng([a.seed, 2]).choice(len(space), a.targets, replace=False)]
        results[vname] = {}
        for sname in chosen:
            res = Result()
            for k, tc in enumerate(targets):
                physics.sensor.rng = np.random.default_rng([a.seed, 3, k])  # the same noise for every strategy
                campaign(space, physics, tc, STRATEGIES[sname], a.seed * 1000 + k, true_all, res)
            results[vname][sname] = summarise(res)
            r = results[vname][sname]
            print(f"{vname:9s} {sname:20s} found by 12/16/24: {r['found_by_12']:.0%} {r['found_by_16']:.0%} "
                  f"{r['found_by_24']:.0%}  within {WITHIN} by 24: {r['within_by_24']:.0%}  "
                  f"median to within: {r['median_to_within']:g}" +
                  (f"  ask p95 {r['ask_ms_p95']:.1f} ms" if "ask_ms_p95" in r and sname.startswith("ceid") else ""),
                  flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ceid-benchmark.json").write_text(json.dumps(results, indent=1))
    write_table(results, a, out / "ceid-benchmark.md", time.monotonic() - t_start)
    plot(results, out / "ceid-benchmark.png")
    print(f"wrote {out / 'ceid-benchmark.md'} and {out / 'ceid-benchmark.png'}")
    return 0


def write_table(results: dict, a: argparse.Namespace, path: Path, seconds: float) -> None:
    lines = [f"# CEID benchmark ({a.targets} targets per physics variant, seed {a.seed}, {seconds:.0f} s)", "",
             "Produced by `python benchmarks/optimizer.py`; see its docstring for the variants and measures.", ""]
    for vname, per in results.items():
        lines += [f"## {vname}", "",
                  "| strategy | optimum by 12 | by 16 | by 24 | within 0.005 by 24 | median experiments to 0.005 "
                  "| ask(4) p50 / p95 / max ms |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for sname, r in per.items():
            ask = (f"{r['ask_ms_p50']:.1f} / {r['ask_ms_p95']:.1f} / {r['ask_ms_max']:.1f}"
                   if "ask_ms_p50" in r else "-")
            lines.append(f"| {sname} | {r['found_by_12']:.0%} | {r['found_by_16']:.0%} | {r['found_by_24']:.0%} | "
                         f"{r['within_by_24']:.0%} | {r['median_to_within']:g} | {ask} |")
        lines.append("")
        stops = {s: r["early_stop"] for s, r in per.items() if "early_stop" in r and s.startswith("ceid")}
        for sname, by_noise in stops.items():
            lines += [f"Early stop, {sname} ({vname}): a campaign's `stop_noise`, checked before each batch", "",
                      "| stop_noise | median / p90 experiments | optimum evaluated before the stop "
                      "| median / p90 regret at the stop |", "| --- | --- | --- | --- |"]
            for noise, e in by_noise.items():
                lines.append(f"| {noise} | {e['median_stop']:g} / {e['p90_stop']:g} | {e['found_before_stop']:.0%} | "
                             f"{e['median_regret_at_stop']:.4f} / {e['p90_regret_at_stop']:.4f} |")
            lines.append("")
    path.write_text("\n".join(lines))


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncols = min(4, len(results))
    nrows = -(-len(results) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5 * ncols, 3.6 * nrows), sharey=True, squeeze=False)
    for ax in axes.ravel()[len(results):]:
        ax.set_visible(False)
    for ax, (vname, per) in zip(axes.ravel(), results.items(), strict=False):
        for sname, r in per.items():
            reg = np.maximum(np.array(r["median_regret"]), 1e-4)
            ax.plot(np.arange(1, len(reg) + 1), reg, label=sname)
        ax.axhline(WITHIN, color="grey", ls=":", lw=1)
        ax.set_yscale("log")
        ax.set_title(f"{vname} physics: median best-so-far regret")
        ax.set_xlabel("experiments")
        ax.grid(alpha=0.3)
    for row in axes:
        row[0].set_ylabel("Frechet above the optimum (floor 1e-4)")
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
