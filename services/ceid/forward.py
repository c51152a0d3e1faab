"""The forward model learned from the observed spectra: every candidate's spectrum, and how sure we are.

Per channel k a normalised reading is s = floor_k + 10^-z, with z = x(f) . w_k, where f are the liquids'
volume fractions and x(f) = (f_1 .. f_d, f_i f_j for i < j). Beer-Lambert is the linear part (each
liquid's effective absorbance in the channel); the pairwise products are the discrepancy term (dyes
that interact, a band that is not the sum of its parts, light of several wavelengths in one channel)
and carry a prior whose size is learned: with little evidence for them the model stays Beer-Lambert,
with more it bends to the data. The detector's response is learned as s = floor + c T^g, monotone in
the light T (c and g are absorbed by the linear part: the fractions sum to one); the floor is its
reading at no light (stray light, a leak, a dark reference that is off), with a prior that favours
small ones. Floor, prior size and reading
noise are chosen by the evidence (marginal likelihood); prior size and noise are shared by all
channels (one sensor, one chemistry). Given a target, the fit is local to it: a mixture that read far
from the target counts as a noisier observation (no model of this size is right everywhere, and it
only needs to be right near the optimum). The posterior over each channel's coefficients gives
spectra sampled for every candidate.
"""

from __future__ import annotations

import numpy as np

LN10 = np.log(10.0)
FLOORS = np.array([-0.003, 0.0, 0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.08, 0.12, 0.18])
DISCREPANCY = np.array([0.0, 0.1, 0.3, 1.0, 3.0])  # prior SD of the pairwise terms' coefficients
NOISES = np.array([0.001, 0.003, 0.01, 0.03])  # reading noise (SD)
NEAR = 0.02  # distance from the target at which a reading's noise variance counts double
LINEAR_SD = 10.0  # the linear part is hardly constrained a priori
MIN_LIGHT = 2e-3  # a floor must leave every reading some light (readings are clipped at 0: -0.003 always does)
FLOOR_SCALE = 0.05  # a floor's prior: Laplace, most detectors' being within a few percent of zero


def features(fractions: np.ndarray) -> np.ndarray:
    f = np.asarray(fractions, dtype=float)
    d = f.shape[1]
    return np.column_stack([f] + [f[:, i] * f[:, j] for i in range(d) for j in range(i + 1, d)])


class ForwardModel:
    """Fit on (fractions, spectra) of the observed mixtures; sample the spectra of any mixtures."""

    def __init__(self, fractions: np.ndarray, spectra: np.ndarray, target: np.ndarray | None = None) -> None:
        s = np.asarray(spectra, dtype=float)
        # The grids are in a blank's units; readings in counts or percent are taken in their brightest's.
        self.scale = float(s.max()) if s.max() > 1.5 else 1.0
        s = np.clip(s / self.scale, 0.0, None)
        # The model must be right where the optimum is: a reading far from the target's (by the largest
        # channel difference) counts as a noisier one, so the fit is local to the target and far mixtures
        # only shape it broadly.
        far = 0.0 if target is None else np.abs(s - np.asarray(target, dtype=float) / self.scale).max(axis=1)
        self.relevance = 1.0 + (np.broadcast_to(far, len(s)) / NEAR) ** 2  # noise variance multiplier
        x = features(fractions)
        self.n_linear = np.asarray(fractions).shape[1]
        tables = np.array([self._evidence(x, s[:, k]) for k in range(s.shape[1])])  # (K, floor, prior, noise)
        shared = tables.max(axis=1).sum(axis=0)
        prior, noise = np.unravel_index(int(np.argmax(shared)), shared.shape)
        self.prior, self.noise = float(DISCREPANCY[prior]), float(NOISES[noise])
        self.floors = FLOORS[np.argmax(tables[:, :, prior, noise], axis=1)]
        self.posteriors = [self._posterior(x, s[:, k], fl) for k, fl in enumerate(self.floors)]

    def _prior_var(self, p: int, prior: float) -> np.ndarray:
        return np.r_[np.full(self.n_linear, LINEAR_SD**2), np.full(p - self.n_linear, prior**2)]

    def _evidence(self, x: np.ndarray, s: np.ndarray) -> np.ndarray:
        """log p(s) for every (floor, prior, noise); -inf where a floor is above a reading."""
        n, p = x.shape
        out = np.full((len(FLOORS), len(DISCREPANCY), len(NOISES)), -np.inf)
        for a, floor in enumerate(FLOORS):
            light = s - floor
            if light.min() <= MIN_LIGHT:
                continue
            z = -np.log10(light)
            slope = light * LN10  # |ds/dz|: the change of variables from readings to z
            var = (NOISES[:, None] / slope[None, :]) ** 2 * self.relevance  # reading noise seen in z
            for b, prior in enumerate(DISCREPANCY):
                lam = self._prior_var(p, prior)
                cov = (x * lam) @ x.T + var[:, :, None] * np.eye(n)[None]
                chol = np.linalg.cholesky(cov)
                white = np.linalg.solve(chol, np.broadcast_to(z, (len(NOISES), n))[..., None])[..., 0]
                log_p = (-0.5 * (white**2).sum(axis=1) - np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
                         - np.log(slope).sum() - 0.5 * np.log(self.relevance).sum())
                out[a, b] = log_p - abs(floor) / FLOOR_SCALE
        return out

    def _posterior(self, x: np.ndarray, s: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray]:
        light = s - floor
        z = -np.log10(light)
        lam = self._prior_var(x.shape[1], self.prior)
        cov = (x * lam) @ x.T + np.diag((self.noise / (light * LN10)) ** 2 * self.relevance)
        gain = np.linalg.solve(cov, x * lam)
        post = np.diag(lam) - (x * lam).T @ gain
        return gain.T @ z, 0.5 * (post + post.T)

    def mean(self, fractions: np.ndarray) -> np.ndarray:
        x = features(fractions)
        z = np.column_stack([x @ m for m, _ in self.posteriors])
        return self.scale * (self.floors + 10.0 ** -z)

    def sample(self, fractions: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """(candidates, channels, n) spectra drawn from the posterior."""
        x = features(fractions)
        out = np.empty((len(x), len(self.posteriors), n))
        for k, (m, post) in enumerate(self.posteriors):
            w, v = np.linalg.eigh(post)
            coef = m[:, None] + (v * np.sqrt(np.clip(w, 0, None))) @ rng.standard_normal((len(m), n))
            out[:, k, :] = self.floors[k] + 10.0 ** -(x @ coef)
        return self.scale * out
