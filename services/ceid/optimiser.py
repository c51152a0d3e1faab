"""The ask/tell optimiser and its strategies: `ceid` (default), `random`, `grid`.

    from rainbot.services.ceid.optimiser import Optimiser
    opt = Optimiser(Space.load(), strategy="ceid", seed=0, target=[0.040, 0.319, ...])
    batch = opt.ask(4)
    opt.tell(batch[0], value=0.031, spectrum=[...])

`ceid`: a space-filling (maximin) initial design, then after every batch a surrogate and a batch
acquisition. With spectra, the surrogate is physics-informed: Beer-Lambert makes each channel's
absorbance linear in the mixture's fractions, so a linear model fitted to the observed absorbances
predicts every candidate's spectrum and hence its distance; a Gaussian process on the residuals
learns what the physics misses. Without spectra, a Gaussian process on the values: each batch two
picks among the best point's nearest untried neighbours (lowest mean), the rest by expected
improvement. Batches are chosen by the kriging believer (each pick is fantasised before the next).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import norm

from ...shared.errors import BadInput
from .gp import GP
from .objectives import frechet_many_same_grid
from .space import Space

STRATEGIES = ("ceid", "random", "grid")
WAVELENGTHS = [415, 445, 480, 515, 555, 590, 630, 680]
LOCAL_PICKS, LOCAL_K = 3, 10  # values only: picks per batch among the incumbent's nearest untried neighbours


@dataclass(frozen=True)
class Observation:
    candidate: tuple[int, ...]
    value: float
    spectrum: tuple[float, ...] | None = None


class Optimiser:
    def __init__(self, space: Space, strategy: str = "ceid", seed: int = 0, n_init: int = 8,
                 target: list[float] | None = None, wavelengths: list[float] | None = None,
                 physics: bool = True) -> None:
        if strategy not in STRATEGIES:
            raise BadInput(f"strategy: {strategy!r} is not one of {', '.join(STRATEGIES)}", field="strategy")
        self.space = space
        self.strategy = strategy
        self.seed = seed
        self.n_init = n_init
        self.wavelengths = list(wavelengths or WAVELENGTHS)
        self.target = None if target is None else self._check_spectrum(target, "target")
        self.physics = physics and space.mixture  # proportions and Beer-Lambert only mean something for mixtures
        self.history: list[Observation] = []
        self._seen: set[int] = set()
        self._excluded: set[int] = set()  # rejected by an operator: never proposed again
        self._grid_order: np.ndarray | None = None
        self._proportions = ([tuple(np.round(f, 9)) for f in self._fractions(space.points)] if self.physics
                             else [(i,) for i in range(len(space))])

    # ----------------------------------------------------------------- tell
    def _check_spectrum(self, s: list[float], where: str) -> np.ndarray:
        arr = np.asarray(s, dtype=float)
        if arr.shape != (len(self.wavelengths),):
            raise BadInput(f"{where}: expected {len(self.wavelengths)} channel values, got {arr.size}", field=where)
        if not np.isfinite(arr).all():
            raise BadInput(f"{where}: spectrum values must be finite numbers", field=where)
        return arr

    def set_target(self, spectrum: list[float]) -> None:
        """The spectrum to match (measured once the target formulation is prepared, in a campaign)."""
        self.target = self._check_spectrum(spectrum, "target")

    def tell(self, candidate: tuple[int, ...] | list[int], value: float,
             spectrum: list[float] | None = None, where: str = "observation") -> None:
        """Record one observation; invalid ones are refused whole and change nothing."""
        idx = self.space.check(candidate, where)
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise BadInput(f"{where}: value must be a finite number, got {value!r}", field=where)
        if idx in self._seen:
            raise BadInput(f"{where}: {tuple(candidate)} was already observed (duplicate tell)", field=where)
        spec = None if spectrum is None else tuple(self._check_spectrum(spectrum, where).tolist())
        self.history.append(Observation(tuple(int(c) for c in candidate), float(value), spec))
        self._seen.add(idx)

    def resume(self, observations: list[Observation]) -> None:
        for i, o in enumerate(observations):
            self.tell(o.candidate, o.value, None if o.spectrum is None else list(o.spectrum), f"observation {i + 1}")

    def exclude(self, candidates: list[tuple[int, ...]]) -> None:
        """Never propose these (an operator rejected them); they may still be told if run anyway."""
        for c in candidates:
            self._excluded.add(self.space.check(c, "exclude"))

    def is_new(self, candidate: tuple[int, ...]) -> bool:
        return self.space.check(candidate) not in self._seen

    @property
    def best(self) -> Observation | None:
        return min(self.history, key=lambda o: o.value) if self.history else None

    # ----------------------------------------------------------------- ask
    def ask(self, n: int = 4) -> list[tuple[int, ...]]:
        if n < 1:
            raise BadInput("n: must be >= 1", field="n")
        free = np.array([i for i in range(len(self.space)) if i not in self._seen and i not in self._excluded],
                        dtype=int)
        if len(free) == 0:
            return []
        if self.physics and self.strategy == "ceid":
            # An optical twin of an evaluated mixture (the same proportions) can only repeat its result.
            seen = {self._proportions[i] for i in self._seen}
            distinct = np.array([i for i in free if self._proportions[i] not in seen], dtype=int)
            free = distinct if len(distinct) else free
        n = min(n, len(free))
        rng = np.random.default_rng([self.seed, len(self.history)])
        if self.strategy == "random":
            picks = rng.choice(free, size=n, replace=False)
        elif self.strategy == "grid":
            picks = [i for i in self.grid_order() if i not in self._seen and i not in self._excluded][:n]
        elif len(self.history) < self.n_init:
            picks = self._maximin(free, min(n, self.n_init - len(self.history)) if self.history else n, rng)
            if len(picks) < n:
                picks = list(picks) + list(self._model_batch(np.setdiff1d(free, picks), n - len(picks)))
        else:
            picks = self._model_batch(free, n)
        return [tuple(int(v) for v in self.space.points[i]) for i in picks]

    def grid_order(self) -> np.ndarray:
        """A deterministic space-filling order of the whole set (farthest point from the centre outwards)."""
        if self._grid_order is None:
            u = self.space.unit
            first = int(np.argmin(((u - 0.5) ** 2).sum(axis=1)))
            self._grid_order = np.array(_farthest_order(u, [first], len(u)))
        return self._grid_order

    def _maximin(self, free: np.ndarray, n: int, rng: np.random.Generator) -> list[int]:
        u = self.space.unit
        chosen = sorted(self._seen)
        if not chosen:
            chosen = [int(rng.choice(free))]
            picks = [chosen[0]]
            n -= 1
        else:
            picks = []
        order = _farthest_order(u, chosen, len(chosen) + n, allowed=set(free.tolist()))
        return picks + order[len(chosen):]

    # ----------------------------------------------------------------- surrogates
    def _fractions(self, pts: np.ndarray) -> np.ndarray:
        p = np.asarray(pts, dtype=float)
        return p / p.sum(axis=1, keepdims=True)

    def physics_prediction(self) -> np.ndarray | None:
        """Every candidate's predicted distance from a Beer-Lambert fit to the observed spectra."""
        obs = [o for o in self.history if o.spectrum is not None]
        if not self.physics or self.target is None or len(obs) < len(self.space.names):
            return None
        f = self._fractions(np.array([o.candidate for o in obs]))
        absorb = -np.log10(np.clip(np.array([o.spectrum for o in obs]), 1e-4, None))
        basis, *_ = np.linalg.lstsq(f, absorb, rcond=None)
        pred = 10.0 ** (-(self._fractions(self.space.points) @ basis))
        return frechet_many_same_grid(pred, self.target)

    def features(self) -> np.ndarray:
        """GP inputs. For mixtures (physics on): the liquids' volume fractions, scaled to [0, 1], since
        a mixture's optics depend on its proportions only (2/2/2/2 looks like 1/1/1/1); else the scaled variables."""
        if not self.physics:
            return self.space.unit
        f = self._fractions(self.space.points)
        lo, hi = f.min(axis=0), f.max(axis=0)
        return (f - lo) / np.where(hi > lo, hi - lo, 1)

    def _surrogate(self) -> tuple[np.ndarray, np.ndarray, list[int], list[float]]:
        """The model's parts: GP inputs, its prior mean (the physics prediction, or 0), and the observed
        points with their residuals from that prior."""
        u = self.features()
        xs = [self.space.index[o.candidate] for o in self.history]
        ys = np.array([o.value for o in self.history])
        phys = self.physics_prediction()
        base = phys if phys is not None else np.zeros(len(self.space))
        return u, base, xs, list(ys - base[xs])

    def _gp_noise(self) -> float:
        return 1e-2 if self.physics_prediction() is not None else 1e-3

    def _model_batch(self, free: np.ndarray, n: int) -> list[int]:
        u, base, fx, fy = self._surrogate()
        phys = self.physics_prediction()
        ys = np.array([o.value for o in self.history])
        best_at = self.space.index[self.best.candidate] if self.history else None
        picks: list[int] = []
        for k in range(n):
            gp = GP(noise=self._gp_noise()).fit(u[fx], np.array(fy))
            mu, sd = gp.predict(u[free])
            mean = base[free] + mu
            if phys is not None:
                score = mean - 0.5 * sd  # confident physics: exploit, with a little exploration
            else:
                best = ys.min()
                z = (best - mean) / np.maximum(sd, 1e-12)
                score = -((best - mean) * norm.cdf(z) + sd * norm.pdf(z))  # -EI
                if k < LOCAL_PICKS and best_at is not None:
                    # Values alone land next to the optimum long before on it: part of each batch searches
                    # the incumbent's nearest untried neighbours (by the model's mean), the rest is EI's.
                    near = np.argsort(((u[free] - u[best_at]) ** 2).sum(axis=1))
                    near = [j for j in near if free[j] not in picks][:LOCAL_K]
                    score = np.full(len(free), np.inf)
                    score[near] = mean[near]
            for p in picks:
                score[free == p] = np.inf
            j = int(np.argmin(score))
            picks.append(int(free[j]))
            fx.append(int(free[j]))
            fy.append(float(mu[j]))  # kriging believer
        return picks

    def optimistic_gain(self) -> float | None:
        """By how much the most promising candidate not yet measured could still beat the best, on the
        model's optimistic bound (mean - 2 sd); None before the model is fitted (the initial design)."""
        free = np.array([i for i in range(len(self.space)) if i not in self._seen and i not in self._excluded],
                        dtype=int)
        if len(self.history) < max(2, self.n_init) or len(free) == 0:
            return None
        u, base, fx, fy = self._surrogate()
        mu, sd = GP(noise=self._gp_noise()).fit(u[fx], np.array(fy)).predict(u[free])
        best = min(o.value for o in self.history)
        return float(best - np.min(base[free] + mu - 2.0 * sd))


def _farthest_order(u: np.ndarray, start: list[int], total: int, allowed: set[int] | None = None) -> list[int]:
    """Greedy maximin: repeatedly add the allowed point farthest from every chosen one (ties: lowest index)."""
    chosen = list(start)
    dmin = np.full(len(u), np.inf)
    for c in chosen:
        dmin = np.minimum(dmin, ((u - u[c]) ** 2).sum(axis=1))
    mask = np.ones(len(u), dtype=bool)
    if allowed is not None:
        mask[:] = False
        mask[list(allowed)] = True
    mask[chosen] = False
    while len(chosen) < total and mask.any():
        d = np.where(mask, dmin, -1.0)
        j = int(np.argmax(d))
        chosen.append(j)
        mask[j] = False
        dmin = np.minimum(dmin, ((u - u[j]) ** 2).sum(axis=1))
    return chosen
