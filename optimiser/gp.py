"""A small Gaussian process (RBF kernel; lengthscale and input warping by marginal likelihood): enough for
<= a few hundred points.

Inputs are in [0, 1] per dimension. Each is warped as (1 - exp(-c u)) / (1 - exp(-c)) (c = 0: unwarped),
which stretches the low end and compresses the high one: a mixture's optics change fastest where a dye
is scarce and barely where it dominates (Beer-Lambert saturates: dT/df is proportional to T), so one
lengthscale can fit the warped space where it fits the fractions themselves badly. The evidence picks
c with the lengthscale (c = 0 among them: no warping where it does not help). `ard_scales` fits one
lengthscale per input instead, for a model that wants to know which inputs matter (whereabouts.py).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.optimize import minimize

LENGTHSCALES = (0.08, 0.15, 0.25, 0.4, 0.6, 1.0, 1.6)
WARPS = (0.0, 2.0, 5.0, 10.0)  # c of the input warping
ARD_PRIOR = (np.log(0.5), 1.0)  # per-input log lengthscale: mean and SD (few points; keeps the fit tame)
ARD_CLIP = 3.0  # no input counts more than this many times the (geometric) average, or less than its inverse


def warp(x: np.ndarray, c: float) -> np.ndarray:
    return x if c == 0 else (1 - np.exp(-c * x)) / (1 - np.exp(-c))


def rbf(a: np.ndarray, b: np.ndarray, ls: float) -> np.ndarray:
    """The RBF kernel between the rows of a and of b."""
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)
    return np.exp(-0.5 * d2 / ls**2)


class GP:
    def __init__(self, noise: float = 1e-3) -> None:
        self.noise = noise

    def fit(self, x: np.ndarray, y: np.ndarray) -> GP:
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        self.mu = float(y.mean())
        self.sd = float(y.std()) or 1.0
        self.yn = (y - self.mu) / self.sd
        best = None
        for c in WARPS:
            xw = warp(x, c)
            for ls in LENGTHSCALES:
                k = rbf(xw, xw, ls) + self.noise * np.eye(len(xw))
                try:
                    chol = np.linalg.cholesky(k)
                except np.linalg.LinAlgError:
                    continue
                alpha = np.linalg.solve(chol.T, np.linalg.solve(chol, self.yn))
                lml = -0.5 * self.yn @ alpha - np.log(np.diag(chol)).sum()
                if best is None or lml > best[0]:
                    best = (lml, c, ls, xw, chol, alpha)
        assert best is not None
        _, self.warp_c, self.ls, self.x, self.chol, self.alpha = best
        return self

    def predict(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ks = rbf(warp(np.asarray(xs, dtype=float), self.warp_c), self.x, self.ls)
        mean = ks @ self.alpha
        v = np.linalg.solve(self.chol, ks.T)
        var = np.maximum(1.0 - (v**2).sum(axis=0), 1e-12)
        return self.mu + self.sd * mean, self.sd * np.sqrt(var)


def ard_scales(x: np.ndarray, y: np.ndarray, noise: float = 1e-3) -> np.ndarray:
    """Per-input factors that make one lengthscale fit: 1 / each input's own lengthscale (RBF, fitted by
    maximum a posteriori marginal likelihood with a learned noise above `noise`), relative to their
    geometric mean and clipped to [1/ARD_CLIP, ARD_CLIP]. Inputs a function barely depends on shrink."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    y = (y - y.mean()) / (y.std() or 1.0)
    n, d = x.shape
    sq = (x[:, None, :] - x[None, :, :]) ** 2  # n x n x d
    mean, sd = ARD_PRIOR

    def objective(t: np.ndarray) -> tuple[float, np.ndarray]:
        inv = np.exp(-2.0 * t[:d])
        k = np.exp(-0.5 * sq @ inv)
        extra = np.exp(t[d])
        try:
            factor = cho_factor(k + (noise + extra) * np.eye(n), lower=True)
        except np.linalg.LinAlgError:
            return 1e10, np.zeros(d + 1)
        alpha = cho_solve(factor, y)
        w = cho_solve(factor, np.eye(n)) - np.outer(alpha, alpha)  # d(-log evidence)/dK, times 2
        value = 0.5 * y @ alpha + np.log(np.diag(factor[0])).sum() + 0.5 * (((t[:d] - mean) / sd) ** 2).sum()
        grad = np.empty(d + 1)
        grad[:d] = 0.5 * np.einsum("ij,ijk->k", w * k, sq) * inv + (t[:d] - mean) / sd**2
        grad[d] = 0.5 * np.trace(w) * extra
        return float(value), grad

    start = np.r_[np.full(d, mean), np.log(1e-2)]
    fit = minimize(objective, start, jac=True, method="L-BFGS-B", bounds=[(-3.0, 2.0)] * d + [(-9.0, 0.0)])
    scales = np.exp(-fit.x[:d])
    return np.clip(scales / np.exp(np.log(scales).mean()), 1 / ARD_CLIP, ARD_CLIP)
