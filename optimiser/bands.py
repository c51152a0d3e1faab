"""The forward model's second stage: every channel sees several latent bands of light.

A channel is not one wavelength. Its filter has tails, light leaks past it, its centre may not be the
datasheet's: what it reads is the light of many wavelengths, each Beer-Lambert in the volume
fractions f. So a reading is modelled as

    s_k(f) = floor_k + (sum_j R_kj 10^(-A_j . f)) ^ gamma_k,    R_kj = exp(rho_kj) > 0, R_jj = 1,

with J latent bands (one per channel), A_j the liquids' absorbances in band j (the dyes' effective
spectra), R the light of each band reaching each channel (the filters, the leak) and gamma_k the
detector's monotone response, all learned. With R diagonal and gamma 1 it is the channel-by-channel
Beer-Lambert model; a channel that mixes light bends as the data show. Started from the first stage
(forward.ForwardModel: its absorbances and floors, and the reading noise and the relevance of each
observation it chose by the evidence), fitted by maximum a posteriori, and sampled from the Laplace
approximation of the posterior through the linearised prediction (the delta method).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .forward import LN10, ForwardModel

ABSORBANCE_SD = 5.0  # prior SD of each absorbance around the first stage's (weak: the data decide)
LIGHT_SD = 1.5  # prior SD of log R around its start (a band's light may change e-fold and more)
LEAK = 0.02  # the start's (and the prior's) share of each other band's light reaching a channel
FLOOR_SD = 0.05  # prior SD of a floor (most detectors read within a few percent of zero in the dark)
GAMMA_SD = 0.3  # prior SD of log gamma (a detector's response is close to linear)
STEPS = 200  # at most, of the fit


class LatentBands:
    def __init__(self, fractions: np.ndarray, first: ForwardModel) -> None:
        """Fit to the readings the first stage was fitted to (in its scale), at their volume fractions."""
        self.f = np.asarray(fractions, dtype=float)
        self.scale = first.scale
        self.s = first.readings
        k = self.n_channels = self.s.shape[1]
        self.weight = 1.0 / (first.noise * np.sqrt(first.relevance))  # of each observation's residuals
        a0 = first.coef_mean[:, : self.f.shape[1]]  # (bands, liquids): the first stage's absorbances
        # Band j reaches channel j in full (R_jj = 1): a band's brightness is its absorbances' common
        # offset (the fractions sum to one), so leaving R_jj free too would let the two trade without end.
        self.across = ~np.eye(k, dtype=bool)  # the free entries of R
        rho0 = np.full(int(self.across.sum()), np.log(LEAK))
        self.a_shape = a0.shape
        self.prior_mean = np.concatenate([a0.ravel(), rho0, np.zeros(2 * k)])
        self.prior_sd = np.concatenate([np.full(a0.size, ABSORBANCE_SD), np.full(rho0.size, LIGHT_SD),
                                        np.full(k, FLOOR_SD), np.full(k, GAMMA_SD)])
        start = np.concatenate([a0.ravel(), rho0, first.floors, np.zeros(k)])
        self.theta, jac = _levenberg_marquardt(self._residuals, self._jacobian, start)
        self.cov = np.linalg.inv(jac.T @ jac)  # the Laplace approximation (the Gauss-Newton Hessian)
        self.floors = self._unpack(self.theta)[2]

    def _unpack(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Absorbances (bands, liquids), log R (channels, bands), floors, log gamma."""
        k, na = self.n_channels, self.a_shape[0] * self.a_shape[1]
        nr = int(self.across.sum())
        rho = np.zeros(self.across.shape)
        rho[self.across] = theta[na:na + nr]
        return theta[:na].reshape(self.a_shape), rho, theta[na + nr:na + nr + k], theta[na + nr + k:]

    def _light(self, theta: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each band's transmission (mixtures, bands), its reach (channels, bands), each channel's total."""
        a, rho, _, _ = self._unpack(theta)
        bands, reach = 10.0 ** -(f @ a.T), np.exp(rho)
        return bands, reach, np.maximum(bands @ reach.T, 1e-300)

    def _predict(self, theta: np.ndarray, f: np.ndarray) -> np.ndarray:
        _, _, floors, log_gamma = self._unpack(theta)
        return floors + self._light(theta, f)[2] ** np.exp(log_gamma)

    def _gradient(self, theta: np.ndarray, f: np.ndarray) -> np.ndarray:
        """d prediction / d theta: (mixtures, channels, parameters)."""
        bands, reach, total = self._light(theta, f)
        gamma, k, m = np.exp(self._unpack(theta)[3]), self.n_channels, len(f)
        d_a = -LN10 * np.einsum("iq,kj,ij->ikjq", f, reach, bands).reshape(m, k, -1)
        rows, cols = np.nonzero(self.across)  # R_rc reaches channel r only
        d_rho = np.zeros((m, k, len(rows)))  # (mixtures, channels, free entries of R)
        d_rho[:, rows, np.arange(len(rows))] = reach[rows, cols] * bands[:, cols]
        d_total = np.concatenate([d_a, d_rho], axis=2) * (gamma * total ** (gamma - 1))[:, :, None]
        d_gamma = np.eye(k)[None] * (gamma * total**gamma * np.log(total))[:, :, None]
        return np.concatenate([d_total, np.broadcast_to(np.eye(k), (m, k, k)), d_gamma], axis=2)

    def _residuals(self, theta: np.ndarray) -> np.ndarray:
        data = (self.s - self._predict(theta, self.f)) * self.weight[:, None]
        return np.concatenate([data.ravel(), (theta - self.prior_mean) / self.prior_sd])

    def _jacobian(self, theta: np.ndarray) -> np.ndarray:
        data = -(self._gradient(theta, self.f) * self.weight[:, None, None]).reshape(-1, len(theta))
        return np.vstack([data, np.diag(1.0 / self.prior_sd)])

    def mean(self, fractions: np.ndarray) -> np.ndarray:
        return self.scale * self._predict(self.theta, np.asarray(fractions, dtype=float))

    def sample(self, fractions: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """(mixtures, channels, n) spectra drawn from the linearised posterior."""
        f = np.asarray(fractions, dtype=float)
        shift = np.linalg.cholesky(self.cov) @ rng.standard_normal((len(self.theta), n))
        return self.scale * (self._predict(self.theta, f)[:, :, None]
                             + np.einsum("ckp,pn->ckn", self._gradient(self.theta, f), shift))


def _levenberg_marquardt(residuals: Callable[[np.ndarray], np.ndarray], jacobian: Callable[[np.ndarray], np.ndarray],
                         theta: np.ndarray, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Minimise |residuals|^2 by Levenberg-Marquardt on the normal equations (Marquardt's diagonal
    damping); returns the minimum and the Jacobian there. (scipy's least_squares spends three quarters
    of its time here in a singular value decomposition per step: 160 of 220 ms a fit; this takes 20-35.)"""
    r = residuals(theta)
    cost, damping, jac = r @ r, 1e-3, jacobian(theta)
    for _ in range(STEPS):
        h, g = jac.T @ jac, jac.T @ r
        while True:
            new = theta - np.linalg.solve(h + damping * np.diag(np.diag(h)), g)
            r_new = residuals(new)
            cost_new = r_new @ r_new
            if cost_new < cost:
                break
            damping *= 4.0
            if damping > 1e10:  # no step downhill: a minimum
                return theta, jac
        converged = cost - cost_new < tol * cost
        theta, r, cost, damping = new, r_new, cost_new, max(damping / 3.0, 1e-9)
        jac = jacobian(theta)
        if converged:
            break
    return theta, jac
