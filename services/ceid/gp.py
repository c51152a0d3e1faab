"""A small Gaussian process (RBF kernel, lengthscale by marginal likelihood): enough for <= a few hundred points."""

from __future__ import annotations

import numpy as np

LENGTHSCALES = (0.08, 0.15, 0.25, 0.4, 0.6, 1.0, 1.6)


class GP:
    def __init__(self, noise: float = 1e-3) -> None:
        self.noise = noise

    def fit(self, x: np.ndarray, y: np.ndarray) -> GP:
        self.x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        self.mu = float(y.mean())
        self.sd = float(y.std()) or 1.0
        self.yn = (y - self.mu) / self.sd
        best = None
        for ls in LENGTHSCALES:
            k = self._k(self.x, self.x, ls) + self.noise * np.eye(len(self.x))
            try:
                chol = np.linalg.cholesky(k)
            except np.linalg.LinAlgError:
                continue
            alpha = np.linalg.solve(chol.T, np.linalg.solve(chol, self.yn))
            lml = -0.5 * self.yn @ alpha - np.log(np.diag(chol)).sum()
            if best is None or lml > best[0]:
                best = (lml, ls, chol, alpha)
        assert best is not None
        _, self.ls, self.chol, self.alpha = best
        return self

    @staticmethod
    def _k(a: np.ndarray, b: np.ndarray, ls: float) -> np.ndarray:
        d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)
        return np.exp(-0.5 * d2 / ls**2)

    def predict(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ks = self._k(np.asarray(xs, dtype=float), self.x, self.ls)
        mean = ks @ self.alpha
        v = np.linalg.solve(self.chol, ks.T)
        var = np.maximum(1.0 - (v**2).sum(axis=0), 1e-12)
        return self.mu + self.sd * mean, self.sd * np.sqrt(var)
