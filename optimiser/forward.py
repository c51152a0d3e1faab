"""The forward model learned from the observed spectra: every candidate's spectrum, and how sure we are.

Per channel k a normalised reading is s = floor_k + 10^-z, with z = x(f) . w_k, where f are the liquids'
volume fractions and x(f) = (f_1 .. f_d, f_i f_j for i < j). Beer-Lambert is the linear part (each
liquid's effective absorbance in the channel); the pairwise products are the discrepancy term (dyes
that interact, a band that is not the sum of its parts, light of several wavelengths in one channel)
and carry a prior whose size is learned: with little evidence for them the model stays Beer-Lambert,
with more it bends to the data. The detector's response is learned as s = floor + c T^g, monotone in
the light T (c and g are absorbed by the linear part: the fractions sum to one); the floor is its
reading at no light (stray light, a leak, a dark reference that is off), with a prior that favours
small ones. Each channel's floor is chosen by its own evidence (marginal likelihood); then, by the
evidence of all channels together, the prior size, the reading noise (one sensor, one chemistry) and
how much neighbouring channels' discrepancies resemble each other (filters overlap, a leak or a
complex is seen by several channels alike): the discrepancy coefficients of channels k and l correlate
as CHANNEL_CORRELATION ** |k - l| (channels in wavelength order), so what eight mixtures cannot tell
one channel alone, its neighbours help to. Given a target, the fit is local to it: a mixture that read
far from the target counts as a noisier observation (no model of this size is right everywhere, and it
only needs to be right near the optimum). The joint posterior over all channels' coefficients gives
spectra sampled for every candidate. (The optimiser's first model; bands.py's latent bands start from it.)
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
CHANNEL_CORRELATION = np.array([0.0, 0.5, 0.8, 0.95])  # of adjacent channels' discrepancy coefficients


def features(fractions: np.ndarray) -> np.ndarray:
    f = np.asarray(fractions, dtype=float)
    d = f.shape[1]
    return np.column_stack([f] + [f[:, i] * f[:, j] for i in range(d) for j in range(i + 1, d)])


class ForwardModel:
    """Fit on (fractions, spectra) of the observed mixtures; sample the spectra of any mixtures."""

    def __init__(self, fractions: np.ndarray, spectra: np.ndarray, target: np.ndarray | None = None,
                 wavelengths: list[float] | None = None) -> None:
        s = np.asarray(spectra, dtype=float)
        # The grids are in a blank's units; readings in counts or percent are taken in their brightest's.
        self.scale = float(s.max()) if s.max() > 1.5 else 1.0
        s = self.readings = np.clip(s / self.scale, 0.0, None)  # the latent bands fit these too
        # The model must be right where the optimum is: a reading far from the target's (by the largest
        # channel difference) counts as a noisier one, so the fit is local to the target and far mixtures
        # only shape it broadly.
        far = 0.0 if target is None else np.abs(s - np.asarray(target, dtype=float) / self.scale).max(axis=1)
        self.relevance = 1.0 + (np.broadcast_to(far, len(s)) / NEAR) ** 2  # noise variance multiplier
        x = features(fractions)
        self.n_linear = np.asarray(fractions).shape[1]
        self._pairs = np.arange(x.shape[1]) >= self.n_linear
        tables = np.array([self._evidence(x, s[:, k]) for k in range(s.shape[1])])  # (K, floor, prior, noise)
        prior, noise = np.unravel_index(int(np.argmax(tables.max(axis=1).sum(axis=0))), tables.shape[2:])
        self.floors = FLOORS[np.argmax(tables[:, :, prior, noise], axis=1)]
        # how far apart two channels are: by their places in wavelength order (as given, without wavelengths)
        rank = np.argsort(np.argsort(wavelengths)) if wavelengths is not None else np.arange(s.shape[1])
        self._fit_jointly(x, s, np.abs(np.subtract.outer(rank, rank)))

    def _evidence(self, x: np.ndarray, s: np.ndarray) -> np.ndarray:
        """One channel's log p(s) for every (floor, prior, noise); -inf where a floor is above a reading."""
        light = s[None, :] - FLOORS[:, None]  # (floor, observation)
        usable = light.min(axis=1) > MIN_LIGHT
        light = np.where(usable[:, None], light, 1.0)
        slope = light * LN10  # |ds/dz|: the change of variables from readings to z
        z = np.broadcast_to(-np.log10(light)[:, None, None, :], (len(FLOORS), len(NOISES), 1, len(s)))
        var = (NOISES[None, :, None, None] / slope[:, None, None, :]) ** 2 * self.relevance
        data = _Data(x, z, var)
        log_p = np.stack([data.evidence(*self._prior(np.ones((1, 1)), prior)) for prior in DISCREPANCY], axis=1)
        log_p = log_p - (np.log(slope).sum(axis=1) + np.abs(FLOORS) / FLOOR_SCALE)[:, None, None]
        return np.where(usable[:, None, None], log_p, -np.inf)

    def _fit_jointly(self, x: np.ndarray, s: np.ndarray, lags: np.ndarray) -> None:
        """Given the floors: correlation, prior size and noise by the joint evidence, then the posterior
        over every channel's coefficients (stacked channel by channel)."""
        light = (s - self.floors).T  # (channels, observations)
        z = np.broadcast_to(-np.log10(light), (len(NOISES), *light.shape))
        data = _Data(x, z, (NOISES[:, None, None] / (light * LN10)) ** 2 * self.relevance)
        grid = [(float(rho), float(prior)) for rho in CHANNEL_CORRELATION for prior in DISCREPANCY]
        priors = [self._prior(rho**lags, prior) for rho, prior in grid]
        log_p = np.array([data.evidence(*pr) for pr in priors])  # (correlation x prior, noise)
        g, n = np.unravel_index(int(np.argmax(log_p)), log_p.shape)
        (self.correlation, self.prior), self.noise = grid[g], float(NOISES[n])
        mean, self.coef_cov = data.posterior(n, *priors[g][:2])
        self.coef_mean = mean.reshape(len(light), -1)

    def _prior(self, corr: np.ndarray, prior: float) -> tuple[np.ndarray, np.ndarray, float]:
        """The coefficients' prior for channels correlated as `corr`: which coefficients are free (without
        a discrepancy, the linear part alone), their precision and its log determinant."""
        k, pairs = len(corr), self._pairs
        keep = np.tile(~pairs | (prior > 0), k)
        prec = np.kron(np.eye(k), np.diag(~pairs / LINEAR_SD**2))
        logdet = k * self.n_linear * np.log(LINEAR_SD**2)
        if prior > 0:
            prec = prec + np.kron(np.linalg.inv(corr), np.diag(pairs / prior**2))
            logdet += pairs.sum() * (k * np.log(prior**2) + np.linalg.slogdet(corr)[1])
        return keep, prec[np.ix_(keep, keep)], float(logdet)

    def mean(self, fractions: np.ndarray) -> np.ndarray:
        return self.scale * (self.floors + 10.0 ** -(features(fractions) @ self.coef_mean.T))

    def sample(self, fractions: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """(candidates, channels, n) spectra drawn from the posterior."""
        w, v = np.linalg.eigh(self.coef_cov)
        k, p = self.coef_mean.shape
        coef = self.coef_mean.reshape(-1, 1) + (v * np.sqrt(np.clip(w, 0, None))) @ rng.standard_normal((k * p, n))
        z = np.einsum("cp,kpn->ckn", features(fractions), coef.reshape(k, p, n))
        return self.scale * (self.floors[None, :, None] + 10.0 ** -z)


class _Data:
    """Channels' z values with their noise variances, (..., channels, observations), seen by Bayesian
    linear regression on x; computed in the coefficients' space, so the cost does not grow with the
    observations. Leading axes are a batch (grid points of floors or noises)."""

    def __init__(self, x: np.ndarray, z: np.ndarray, var: np.ndarray) -> None:
        k, p = z.shape[-2], x.shape[1]
        blocks = np.einsum("ip,...ki,iq->...kpq", x, 1 / var, x)  # X' D^-1 X per channel
        self.info = np.einsum("...kpq,kl->...kplq", blocks, np.eye(k)).reshape(*z.shape[:-2], k * p, k * p)
        self.proj = np.einsum("ip,...ki->...kp", x, z / var).reshape(*z.shape[:-2], k * p)  # X' D^-1 z
        self.base = -0.5 * ((z**2 / var).sum(axis=(-2, -1)) + np.log(var).sum(axis=(-2, -1))
                            + z.shape[-1] * k * np.log(2 * np.pi))

    def _solve(self, keep: np.ndarray, prec: np.ndarray, at: tuple = ()) -> tuple[np.ndarray, np.ndarray]:
        """The Cholesky factor of the posterior precision and the whitened projection (batch entries `at`:
        all by default)."""
        idx = np.flatnonzero(keep)
        info, proj = self.info[at], self.proj[at]
        chol = np.linalg.cholesky(prec + info[..., idx[:, None], idx[None, :]])
        return chol, np.linalg.solve(chol, proj[..., idx, None])[..., 0]

    def evidence(self, keep: np.ndarray, prec: np.ndarray, logdet_prior: float) -> np.ndarray:
        """log p(z) for each batch entry."""
        chol, white = self._solve(keep, prec)
        return (self.base + 0.5 * (white**2).sum(axis=-1) - 0.5 * logdet_prior
                - np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(axis=-1))

    def posterior(self, at: int, keep: np.ndarray, prec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The coefficients' posterior mean and covariance for batch entry `at` (zero where not `keep`)."""
        chol, white = self._solve(keep, prec, (at,))
        root = np.linalg.inv(chol)
        mean, cov = np.zeros(len(keep)), np.zeros((len(keep), len(keep)))
        mean[keep] = root.T @ white
        cov[np.ix_(keep, keep)] = root.T @ root
        return mean, cov
