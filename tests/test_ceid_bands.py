"""The forward model's second stage: channels that see the light of many wavelengths."""

from __future__ import annotations

import numpy as np
from rainbot.optimiser.bands import LatentBands
from rainbot.optimiser.forward import ForwardModel
from rainbot.optimiser.space import Space

SPACE = Space.load()
FRACTIONS = SPACE.points / SPACE.points.sum(axis=1, keepdims=True)
WL = np.arange(400.0, 701.0, 10.0)
CENTRES = np.array([415, 445, 480, 515, 555, 590, 630, 680.0])


def _band(centre: float, width: float) -> np.ndarray:
    return np.exp(-0.5 * ((WL - centre) / width) ** 2)


# three dyes with two bands each (absorbance per unit fraction, on a 10 nm grid); water absorbs nothing
DYES = np.array([2.4 * _band(500, 35) + 1.5 * _band(540, 20),
                 2.0 * _band(420, 30) + 1.2 * _band(455, 25),
                 2.6 * _band(615, 30) + 1.3 * _band(665, 20),
                 0.0 * WL])


def filters(width: float, leak: float) -> np.ndarray:
    """Channel responses: Lorentzian filters (wide tails) and a share of light from everywhere."""
    tails = 1.0 / (1.0 + ((WL[None, :] - CENTRES[:, None]) / width) ** 2)
    return tails + leak * tails.sum(axis=1, keepdims=True) / len(WL)


def world(f: np.ndarray, response: np.ndarray) -> np.ndarray:
    light = 10.0 ** -(np.asarray(f) @ DYES)  # (mixtures, wavelengths)
    return light @ response.T / response.sum(axis=1)


def fit(response: np.ndarray, n: int, seed: int) -> tuple[ForwardModel, LatentBands]:
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(SPACE), n, replace=False)
    spectra = world(FRACTIONS[idx], response) + rng.normal(0, 0.001, (n, len(CENTRES)))
    first = ForwardModel(FRACTIONS[idx], spectra)
    return first, LatentBands(FRACTIONS[idx], first)


def test_latent_bands_learn_channels_that_mix_the_light_of_many_wavelengths():
    response = filters(width=25.0, leak=0.05)
    truth = world(FRACTIONS, response)
    for seed in range(3):
        first, second = fit(response, 12, seed)
        first_error = np.median(np.abs(first.mean(FRACTIONS) - truth))
        second_error = np.median(np.abs(second.mean(FRACTIONS) - truth))
        assert second_error < 0.6 * first_error


def test_on_narrow_channels_the_latent_bands_stay_beer_lambert():
    response = np.array([_band(c, 3.0) for c in CENTRES])  # one wavelength each, near enough
    truth = world(FRACTIONS, response)
    for seed in range(3):
        _, second = fit(response, 8, seed)
        assert np.median(np.abs(second.mean(FRACTIONS) - truth)) < 0.003


def test_the_posterior_covers_what_it_has_not_seen_and_still_says_something():
    """The truth at unseen mixtures lies within the predictive 99 % interval (at least as often as it
    should: a batch hedges on it), and the interval is narrow beside the readings' own spread."""
    response = filters(width=25.0, leak=0.05)
    truth = world(FRACTIONS, response)
    rng = np.random.default_rng(5)
    for seed in range(3):
        _, second = fit(response, 12, seed)
        lo, hi = np.quantile(second.sample(FRACTIONS, 256, rng), [0.005, 0.995], axis=2)
        assert ((truth >= lo) & (truth <= hi)).mean() > 0.9
        assert np.median(hi - lo) < 0.25 * truth.std(axis=0).min()


def test_the_fit_uses_exact_derivatives():
    _, second = fit(filters(width=25.0, leak=0.05), 10, 0)
    theta = second.theta + np.random.default_rng(1).normal(0, 0.05, second.theta.shape)
    numeric = np.empty((len(second._residuals(theta)), len(theta)))
    for i in range(len(theta)):
        step = np.zeros_like(theta)
        step[i] = 1e-6
        numeric[:, i] = (second._residuals(theta + step) - second._residuals(theta - step)) / 2e-6
    np.testing.assert_allclose(second._jacobian(theta), numeric, atol=1e-5 * np.abs(numeric).max())


def test_readings_in_two_count_scales_give_the_same_predictions():
    rng = np.random.default_rng(4)
    idx = rng.choice(len(SPACE), 10, replace=False)
    spectra = world(FRACTIONS[idx], filters(25.0, 0.05)) + rng.normal(0, 0.001, (10, 8))
    models = [LatentBands(FRACTIONS[idx], ForwardModel(FRACTIONS[idx], spectra * k))
              for k in (1000.0, 65535.0)]
    np.testing.assert_allclose(models[0].mean(FRACTIONS) / 1000.0, models[1].mean(FRACTIONS) / 65535.0, rtol=1e-6)


def test_dark_and_negative_readings_give_finite_predictions():
    rng = np.random.default_rng(2)
    idx = rng.choice(len(SPACE), 8, replace=False)
    spectra = world(FRACTIONS[idx], filters(25.0, 0.05))
    spectra[0, :3] = [0.0, -0.004, 0.0]  # dark-subtracted readings of a black mixture
    bands = LatentBands(FRACTIONS[idx], ForwardModel(FRACTIONS[idx], spectra))
    assert np.isfinite(bands.mean(FRACTIONS)).all()
    assert np.isfinite(bands.sample(FRACTIONS, 16, rng)).all()
