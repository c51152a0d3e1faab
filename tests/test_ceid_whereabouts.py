"""Values alone: the posterior over the optimum's whereabouts (optimiser/whereabouts.py)."""

from __future__ import annotations

import numpy as np
from rainbot.optimiser import whereabouts
from rainbot.optimiser.optimiser import Optimiser
from rainbot.optimiser.space import Space
from scipy.stats import multivariate_normal

SPACE = Space.load()
BASIS = np.random.default_rng(0).uniform(0.05, 1.5, size=(4, 8))
BASIS[3] = 0.0  # water absorbs nothing


def spectrum(c: tuple[int, ...]) -> np.ndarray:
    f = np.array(c, float) / sum(c)
    return 10 ** -(f @ BASIS)


def test_the_profiled_likelihood_is_the_gaussian_at_its_best_scale():
    """The bordered Cholesky's shortcut against scipy's density: equal at the profiled scale a, and
    no other a does better."""
    rng = np.random.default_rng(1)
    for n in (1, 5, 12):
        a_ = rng.normal(size=(n, n))
        cov = a_ @ a_.T / n + whereabouts.NOISE * np.eye(n)
        g = rng.uniform(0.1, 1.4, n)
        y = 0.7 * g * (1 + 0.2 * rng.normal(size=n))
        bordered = whereabouts._bordered(g[None], y)
        bordered[0, :n, :n] = cov
        got = whereabouts._profiled(bordered, n)[0]
        inv = np.linalg.inv(cov)
        q, s = g @ inv @ y, y @ inv @ y
        a = 2 * s / (q + np.sqrt(q * q + 4 * s * n))
        ll = [multivariate_normal(k * a * g, (k * a) ** 2 * cov).logpdf(y) for k in (1.0, 0.9, 1.1)]
        constant = -0.5 * n * np.log(2 * np.pi)  # left out of the ranking
        assert abs(got + constant - ll[0]) < 1e-8
        assert ll[0] > max(ll[1:])


def test_the_optimum_is_the_likeliest_hypothesis_once_the_values_surround_it():
    """Exactly Beer-Lambert values (the largest channel difference) at 16 random candidates: the optimum
    ranks among the first few of ~420 proportions, and the ranking does not depend on the values' units."""
    u = Optimiser(SPACE, "ceid").features()
    target = (4, 3, 4, 2)
    observed = np.random.default_rng(2).choice(len(SPACE), 16, replace=False)
    values = np.array([np.abs(spectrum(tuple(SPACE.points[i])) - spectrum(target)).max() for i in observed])
    hypotheses = np.arange(len(SPACE))
    log_p = whereabouts.log_posterior(u, observed, values, hypotheses)
    likeliest = {tuple(np.round(p / p.sum(), 9)) for p in SPACE.points[np.argsort(-log_p)[:12]]}
    assert tuple(np.round(np.array(target) / sum(target), 9)) in likeliest
    assert np.allclose(whereabouts.log_posterior(u, observed, 1000 * values, hypotheses), log_p)


def test_values_alone_find_the_optimum_in_distinct_untried_batches():
    opt = Optimiser(SPACE, "ceid", seed=1)
    rng = np.random.default_rng(3)
    target = spectrum((2, 4, 1, 3))
    found_at = None
    while len(opt.history) < 24 and found_at is None:
        batch = opt.ask(4)
        proportions = {tuple(np.round(np.array(c) / sum(c), 9)) for c in batch}
        tried = {tuple(np.round(np.array(o.candidate) / sum(o.candidate), 9)) for o in opt.history}
        assert len(proportions) == 4 and not proportions & tried
        for c in batch:
            opt.tell(c, float(np.abs(spectrum(c) + rng.normal(0, 0.002, 8) - target).max()))
            if np.allclose(np.array(c) / sum(c), np.array((2, 4, 1, 3)) / 10):
                found_at = len(opt.history)
    assert found_at is not None and found_at <= 24


def test_scores_below_zero_or_all_alike_still_rank_every_hypothesis():
    """A score that is not a distance (negative), or values all equal: a finite ranking, no crash."""
    u = Optimiser(SPACE, "ceid").features()
    observed = np.arange(0, 400, 40)
    for values in (np.linspace(-1.0, 2.0, len(observed)), np.zeros(len(observed)), np.full(len(observed), 0.3)):
        assert np.isfinite(whereabouts.log_posterior(u, observed, values, np.arange(len(SPACE)))).all()
