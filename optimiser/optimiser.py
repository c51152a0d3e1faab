"""The ask/tell optimiser and its strategies: `ceid` (default), `random`, `grid`.

    from rainbot.optimiser.optimiser import Optimiser
    opt = Optimiser(Space.load(), strategy="ceid", seed=0, target=[0.040, 0.319, ...])
    batch = opt.ask(4)
    opt.tell(batch[0], value=0.031, spectrum=[...])

`ceid`: a space-filling (maximin) initial design, then after every batch a surrogate and a batch
acquisition; every feasible candidate is scored (the space is small and discrete). With spectra and a
target, the surrogate is the forward model learned from the observed spectra, in two models sampled
half each: channel by channel (forward.py: Beer-Lambert in the volume fractions, a discrepancy term and
a detector floor, sized by the evidence) and latent bands (bands.py: every channel sees the light of
several bands, each Beer-Lambert, through a learned monotone response), and each batch is the set of
mixtures most likely to hold the optimum across the posterior samples. From values alone, the
surrogate is the posterior over where the optimum is (whereabouts.py: a value is a distance, zero at the
optimum, growing with a smooth random embedding's distance from it; every proportion is a hypothesis),
and each batch is the likeliest hypotheses not yet tried: the same goal, the batch most likely to hold
the optimum.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..shared.errors import BadInput
from .bands import LatentBands
from .forward import ForwardModel
from .gp import GP
from .objectives import OBJECTIVES, distances
from .space import Space
from .whereabouts import log_posterior

STRATEGIES = ("ceid", "random", "grid")
WAVELENGTHS = [415, 445, 480, 515, 555, 590, 630, 680]
GP_NOISE = 1e-3  # values only: the early stop's Gaussian process's noise (of the normalised values)
SAMPLES = 128  # posterior samples of the forward model per batch


@dataclass(frozen=True)
class Observation:
    candidate: tuple[int, ...]
    value: float
    spectrum: tuple[float, ...] | None = None


class Optimiser:
    def __init__(self, space: Space, strategy: str = "ceid", seed: int = 0, n_init: int = 8,
                 target: list[float] | None = None, wavelengths: list[float] | None = None,
                 physics: bool = True, objective: str = "frechet") -> None:
        if strategy not in STRATEGIES:
            raise BadInput(f"strategy: {strategy!r} is not one of {', '.join(STRATEGIES)}", field="strategy")
        if objective not in OBJECTIVES:
            raise BadInput(f"objective: {objective!r} is not one of {', '.join(OBJECTIVES)}", field="objective")
        self.objective = objective  # how the told values are computed: the model predicts the same distance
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
        self._forecast: tuple[int, tuple[np.ndarray, np.ndarray]] | None = None  # (spectra it was fitted on, it)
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
        self._forecast = None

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
        elif len(self.history) < max(1, self.n_init):  # a model needs an observation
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

    def forecast(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Every candidate's distance to the target under the learned forward model: the posterior mean's,
        and SAMPLES drawn from the posteriors (candidates x samples); None without spectra and a target."""
        obs = [o for o in self.history if o.spectrum is not None]
        if not self.physics or self.target is None or len(obs) < len(self.space.names):
            return None
        if self._forecast is None or self._forecast[0] != len(obs):
            fractions = self._fractions(np.array([o.candidate for o in obs]))
            spectra = np.array([o.spectrum for o in obs])
            # Two models of the optics, neither trusted alone (which physics a bench has is not known):
            # channel by channel with a discrepancy, and latent bands; the batch must cover the optimum
            # under both, so half the samples are each's.
            first = ForwardModel(fractions, spectra, self.target, self.wavelengths)
            second = LatentBands(fractions, first)
            f = self._fractions(self.space.points)
            rng = np.random.default_rng([self.seed, 7, len(obs)])
            mean = distances(self.objective, (first.mean(f) + second.mean(f)) / 2, self.target)
            half = SAMPLES // 2
            spectra_drawn = np.concatenate([first.sample(f, half, rng), second.sample(f, SAMPLES - half, rng)], axis=2)
            drawn = distances(self.objective, spectra_drawn, self.target, axis=1)
            self._forecast = (len(obs), (mean, drawn))
        return self._forecast[1]

    def features(self) -> np.ndarray:
        """GP inputs. For mixtures (physics on): the liquids' volume fractions, scaled to [0, 1], since
        a mixture's optics depend on its proportions only (2/2/2/2 looks like 1/1/1/1); else the scaled variables."""
        if not self.physics:
            return self.space.unit
        f = self._fractions(self.space.points)
        lo, hi = f.min(axis=0), f.max(axis=0)
        return (f - lo) / np.where(hi > lo, hi - lo, 1)

    def _surrogate(self) -> tuple[np.ndarray, list[int], list[float]]:
        """Values alone: the models' inputs (every candidate's) and the observed points with their values."""
        return self.features(), [self.space.index[o.candidate] for o in self.history], [o.value for o in self.history]

    def _model_batch(self, free: np.ndarray, n: int) -> list[int]:
        forecast = self.forecast()
        if forecast is not None:
            return self._likely_optima(free, n, forecast)
        return self._likeliest(free, n)

    def _one_per_proportion(self, order: list[int] | np.ndarray) -> np.ndarray:
        """The first index of each proportion in `order`: one stands for its twins (they look alike)."""
        first: dict[tuple, int] = {}
        for i in order:
            first.setdefault(self._proportions[i], int(i))
        return np.array(list(first.values()), dtype=int)

    def _likeliest(self, free: np.ndarray, n: int) -> list[int]:
        """Values alone: the batch most likely to hold the optimum, the most probable hypotheses under
        the posterior over its whereabouts (whereabouts.py). Every proportion is a hypothesis, evaluated
        ones too (the optimum may be among them), but only untried ones are proposed."""
        u, fx, fy = self._surrogate()
        hypotheses = self._one_per_proportion([*free, *range(len(u))])  # an untried member where one is left
        log_p = log_posterior(u, np.array(fx), np.array(fy), hypotheses)
        proposable = np.isin(hypotheses, free)
        order = np.argsort(-np.where(proposable, log_p, -np.inf), kind="stable")
        return _topped_up([int(hypotheses[j]) for j in order[:min(n, int(proposable.sum()))]], free, n)

    def _likely_optima(self, free: np.ndarray, n: int, forecast: tuple[np.ndarray, np.ndarray]) -> list[int]:
        """The batch most likely to hold the optimum: greedily, the mixture that is the best of the most
        posterior samples the batch does not yet cover (one mixture per proportion: twins look alike)."""
        mean, drawn = forecast
        by_mean = free[np.argsort(mean[free], kind="stable")]
        reps = self._one_per_proportion(by_mean)
        d = drawn[reps]
        picks: list[int] = []
        open_ = np.ones(len(reps), dtype=bool)
        while len(picks) < min(n, len(reps)):
            best_of = np.argmin(np.where(open_[:, None], d, np.inf), axis=0)
            j = int(np.argmax(np.bincount(best_of, minlength=len(reps))))  # ties: the lower mean
            picks.append(int(reps[j]))
            open_[j] = False
        return _topped_up(picks, by_mean, n)

    def optimistic_gain(self) -> float | None:
        """By how much the most promising candidate not yet measured could still beat the best, on the
        model's optimistic bound (mean - 2 sd); None before the model is fitted (the initial design)."""
        free = np.array([i for i in range(len(self.space)) if i not in self._seen and i not in self._excluded],
                        dtype=int)
        if len(self.history) < max(2, self.n_init) or len(free) == 0:
            return None
        best = min(o.value for o in self.history)
        forecast = self.forecast()
        if forecast is not None:
            return float(best - np.quantile(forecast[1][free], 0.025, axis=1).min())
        u, fx, fy = self._surrogate()
        mean, sd = GP(noise=GP_NOISE).fit(u[fx], np.array(fy)).predict(u[free])
        return float(best - np.min(mean - 2.0 * sd))


def _topped_up(picks: list[int], order: np.ndarray, n: int) -> list[int]:
    """The picks, then the first of `order` not among them up to n: where fewer untried proportions are
    left than asked, their twins (one proposal per proportion otherwise)."""
    return picks + [int(i) for i in order if i not in picks][:n - len(picks)]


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
