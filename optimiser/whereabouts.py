"""Values alone: the posterior over which candidate is the optimum (its whereabouts).

A value is a distance between two colours, the candidate's and the target's, so it is zero at the
optimum and grows with how far a candidate's optics are from it. Model the optics as a smooth random
embedding phi of the candidate's inputs (a Gaussian process with an RBF kernel k, in inputs warped as
in gp.py); the squared distance to the optimum c then has a mean proportional to the variogram
2 - 2 k(x, c), so

    v(x) = a (g_c(x) + r z(x)),   g_c(x) = sqrt(2 - 2 k(x, c)),

with z a Gaussian process of covariance K_c(x, y)^2 / (g_c(x) g_c(y)), K_c the kernel of phi(x) - phi(c)
(what the embedding's randomness leaves of the distance, by the delta method; its SD at x is g_c(x),
so the stray is relative), r its size and a the unknown scale (profiled out). Every candidate
proportion is a hypothesis c, scored by the likelihood of the observed values (the space is small and
discrete); the lengthscale, warp and r are marginalised over a grid weighted by their evidence, and
so is the metric: one lengthscale for every input, or each input scaled first by how much it matters
to a Gaussian process fitted to the values (gp.ard_scales: the optics may barely change along some
inputs, e.g. where only near-black channels tell mixtures apart). The batch most likely to hold the
optimum is then the most probable hypotheses not yet evaluated: being the optimum is one event per
candidate, so their probabilities add.
"""

from __future__ import annotations

import numpy as np

from .gp import ard_scales, rbf, warp

WARPS = (0.0, 2.0, 5.0)  # c of gp.warp
LENGTHSCALES = (0.4, 0.6, 1.0, 1.6)  # the embedding's, in warped inputs (shorter: next to no evidence in the benchmark)
RATIOS = (0.2, 0.4)  # r: how far the values stray from the variogram's shape, relative to it
NOISE = 1e-3  # the measurement noise's variance, relative to a^2


def log_posterior(inputs: np.ndarray, observed: np.ndarray, values: np.ndarray, hypotheses: np.ndarray) -> np.ndarray:
    """log P(optimum = hypothesis | values), up to a constant, for each row index in `hypotheses`.

    inputs: every candidate's inputs in [0, 1]; observed: the row indices of the observations, with
    their values (>= 0, lower is better)."""
    y = np.asarray(values, dtype=float)
    y = y - min(0.0, y.min())  # a distance is >= 0 (scores below zero: the lowest seen is taken as zero)
    y = y / (y.std() or 1.0)  # the scale is profiled out; this keeps the arithmetic well sized
    inputs = np.asarray(inputs, dtype=float)
    # The scaled metric's d - 1 fitted scales (their geometric mean is fixed) pay BIC's price, else it
    # would win on evidence it fitted itself: with few values the single lengthscale usually does.
    fitted = 0.5 * (inputs.shape[1] - 1) * np.log(len(y))
    logs = []
    for c in WARPS:
        x = warp(inputs, c)
        logs += _likelihoods(x[observed], x[hypotheses], y)
        scaled = x * ard_scales(x[observed], y)
        logs += [ll - fitted for ll in _likelihoods(scaled[observed], scaled[hypotheses], y)]
    return np.logaddexp.reduce(np.array(logs), axis=0)


def _likelihoods(xo: np.ndarray, xh: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    """Per lengthscale and stray r, the profiled log likelihood of the values under each hypothesis."""
    n = len(y)
    noise = NOISE * np.eye(n)
    out = []
    for ls in LENGTHSCALES:
        koo, koh = rbf(xo, xo, ls), rbf(xh, xo, ls)  # koh: hypotheses x observations
        kc = koo[None] - koh[:, :, None] - koh[:, None, :] + 1.0
        g = np.sqrt(np.maximum(2.0 - 2.0 * koh, 0.0))
        gg = g[:, :, None] * g[:, None, :]
        corr = np.divide(kc**2, gg, out=np.zeros_like(kc), where=gg > 1e-12)  # its diagonal: g^2
        bordered = _bordered(g, y)
        for r in RATIOS:
            bordered[:, :n, :n] = r * r * corr + noise
            out.append(_profiled(bordered, n))
    return out


def _bordered(g: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per hypothesis, an (n + 2)-square matrix whose last two rows and columns border the covariance
    (filled in by the caller) with g and y: its Cholesky factor holds L^-1 g and L^-1 y in its last two
    rows (cheaper than triangular solves, and batched)."""
    m, n = g.shape
    big = ((g**2).sum(axis=1) + (y**2).sum()) / NOISE + 1.0  # keeps the bordered matrix positive definite
    bordered = np.zeros((m, n + 2, n + 2))
    bordered[:, :n, n] = bordered[:, n, :n] = g
    bordered[:, :n, n + 1] = bordered[:, n + 1, :n] = y
    bordered[:, n, n] = bordered[:, n + 1, n + 1] = big
    return bordered


def _profiled(bordered: np.ndarray, n: int) -> np.ndarray:
    """log N(y; a g, a^2 cov) at the best a, per hypothesis, from the bordered matrix (_bordered)."""
    chol = np.linalg.cholesky(bordered)
    lg, ly = chol[:, n, :n], chol[:, n + 1, :n]
    p, q = (lg * lg).sum(axis=1), (lg * ly).sum(axis=1)
    s = np.maximum((ly * ly).sum(axis=1), 1e-300)  # every value zero: s = 0
    t = (q + np.sqrt(q * q + 4.0 * s * n)) / (2.0 * s)  # 1/a maximising the likelihood
    logdet = np.log(np.diagonal(chol[:, :n, :n], axis1=1, axis2=2)).sum(axis=1)
    return n * np.log(t) - 0.5 * (s * t * t - 2.0 * q * t + p) - logdet
