"""The forward model CEID learns from spectra, and the batches it chooses with it."""

from __future__ import annotations

import numpy as np
import pytest
from rainbot.optimiser.forward import ForwardModel
from rainbot.optimiser.optimiser import Optimiser
from rainbot.optimiser.space import Space

SPACE = Space.load()
FRACTIONS = SPACE.points / SPACE.points.sum(axis=1, keepdims=True)
BASIS = np.random.default_rng(0).uniform(0.05, 1.5, size=(4, 8))
BASIS[3] = 0.0  # water absorbs nothing
BAND = np.exp(-0.5 * ((np.arange(8) - 2) / 1.5) ** 2)


def beer_lambert(f: np.ndarray) -> np.ndarray:
    return 10.0 ** -(f @ BASIS)


def not_beer_lambert(f: np.ndarray) -> np.ndarray:
    """4 % stray light, and yellow and blue forming a complex that absorbs around the third channel."""
    return 0.04 + 0.96 * 10.0 ** -(f @ BASIS + 2.0 * (f[..., 1] * f[..., 2])[..., None] * BAND)


def fit(world, n: int, seed: int, scale: float = 1.0) -> tuple[ForwardModel, np.ndarray]:
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(SPACE), n, replace=False)
    spectra = world(FRACTIONS[idx]) + rng.normal(0, 0.002, (n, 8))
    return ForwardModel(FRACTIONS[idx], spectra * scale), idx


def test_the_model_learns_what_beer_lambert_misses():
    model, idx = fit(not_beer_lambert, 12, 0)
    truth = not_beer_lambert(FRACTIONS)
    observed = not_beer_lambert(FRACTIONS[idx]) + np.random.default_rng(0).normal(0, 0.002, (12, 8))
    # Beer-Lambert alone: absorbance linear in the fractions, fitted the same observations
    basis, *_ = np.linalg.lstsq(FRACTIONS[idx], -np.log10(observed), rcond=None)
    linear_error = np.median(np.abs(10.0 ** -(FRACTIONS @ basis) - truth))
    learned_error = np.median(np.abs(model.mean(FRACTIONS) - truth))
    assert learned_error < 0.5 * linear_error
    assert model.prior > 0  # the discrepancy term was called for
    assert (model.floors > 0).sum() >= 4  # and a floor in most channels


def test_on_beer_lambert_the_model_stays_near_beer_lambert():
    for seed in range(3):
        model, _ = fit(beer_lambert, 8, seed)
        assert np.median(np.abs(model.mean(FRACTIONS) - beer_lambert(FRACTIONS))) < 0.002
        assert np.abs(model.floors).max() <= 0.02


def test_neighbouring_channels_share_their_discrepancy_only_when_the_data_say_so():
    """A complex absorbing across a band of channels: neighbours' discrepancies alike, and the model
    learns so; a discrepancy of alternating sign from channel to channel: it keeps them apart."""
    alternating = np.array([1, -1, 1, -1, 1, -1, 1, -1.0])

    def banded(f: np.ndarray) -> np.ndarray:
        return 10.0 ** -(f @ BASIS + 2.0 * (f[..., 1] * f[..., 2])[..., None] * BAND)

    def unlike(f: np.ndarray) -> np.ndarray:
        return 10.0 ** -(f @ BASIS + 2.0 * (f[..., 1] * f[..., 2])[..., None] * alternating)

    for seed in range(3):
        assert fit(banded, 12, seed)[0].correlation >= 0.5
        assert fit(unlike, 12, seed)[0].correlation == 0.0


def test_readings_in_counts_fit_like_readings_in_fractions():
    """The same readings in two count scales give the same predictions, in each one's units."""
    a, _ = fit(not_beer_lambert, 10, 1, scale=1000.0)
    b, _ = fit(not_beer_lambert, 10, 1, scale=65535.0)
    np.testing.assert_allclose(a.mean(FRACTIONS) / 1000.0, b.mean(FRACTIONS) / 65535.0, rtol=1e-9)


def test_dark_and_negative_readings_give_finite_predictions():
    rng = np.random.default_rng(2)
    idx = rng.choice(len(SPACE), 8, replace=False)
    spectra = beer_lambert(FRACTIONS[idx])
    spectra[0, :3] = [0.0, -0.004, 0.0]  # dark-subtracted readings of a black mixture
    model = ForwardModel(FRACTIONS[idx], spectra)
    assert np.isfinite(model.mean(FRACTIONS)).all()
    assert np.isfinite(model.sample(FRACTIONS, 16, rng)).all()


@pytest.mark.parametrize("target", [(4, 3, 4, 2), (1, 2, 5, 3), (3, 3, 1, 1), (2, 5, 2, 4), (5, 1, 3, 2)])
def test_the_first_model_batch_holds_the_optimum_on_a_world_that_is_not_beer_lambert(target):
    rng = np.random.default_rng(1)
    goal = not_beer_lambert(np.array(target) / sum(target))
    opt = Optimiser(SPACE, "ceid", seed=1, target=goal.tolist())
    batches = []
    while len(opt.history) < 12:
        batch = opt.ask(4)
        batches.append(batch)
        for c in batch:
            s = not_beer_lambert(np.array(c) / sum(c)) + rng.normal(0, 0.002, 8)
            opt.tell(c, float(np.abs(s - goal).max()), s.tolist())
    model_batch = batches[2]
    proportions = [tuple(np.round(np.array(c) / sum(c), 9)) for c in model_batch]
    assert len(set(proportions)) == 4  # no two optical twins in one batch
    assert tuple(np.round(np.array(target) / sum(target), 9)) in proportions


def test_the_model_predicts_the_distance_the_campaign_measures():
    """Predicted spectra are scored by the campaign's own objective, many at once (channels on any axis)."""
    from rainbot.optimiser.objectives import OBJECTIVES, distances, spectral_distance
    from rainbot.optimiser.optimiser import WAVELENGTHS

    rng = np.random.default_rng(3)
    spectra, target = rng.uniform(0.05, 0.6, (5, 8, 3)), rng.uniform(0.05, 0.6, 8)
    for kind in OBJECTIVES:
        got = distances(kind, spectra, target, axis=1)
        want = [[spectral_distance(kind, WAVELENGTHS, spectra[i, :, j], target) for j in range(3)] for i in range(5)]
        np.testing.assert_allclose(got, want, rtol=1e-12)
    goal = not_beer_lambert(np.array([4, 3, 4, 2]) / 13)
    forecasts = {}
    for kind in ("l2", "linf"):
        opt = Optimiser(SPACE, "ceid", seed=0, target=goal.tolist(), objective=kind)
        for c in opt.ask(8):
            s = not_beer_lambert(np.array(c) / sum(c))
            opt.tell(c, spectral_distance(kind, WAVELENGTHS, s, goal), s.tolist())
        forecasts[kind] = opt.forecast()
        seen = [SPACE.index[o.candidate] for o in opt.history]
        told = np.array([o.value for o in opt.history])
        assert np.abs(forecasts[kind][0][seen] - told).max() < 0.02  # what it was told, in the same units
    # the same spectra, the same model: an L2 distance is never below the largest channel difference
    assert (forecasts["l2"][0] >= forecasts["linf"][0] - 1e-12).all()
    assert (forecasts["l2"][0] > forecasts["linf"][0] + 1e-3).mean() > 0.9


def test_an_unknown_objective_is_refused():
    from rainbot.shared.errors import BadInput

    with pytest.raises(BadInput, match="objective: 'l3' is not one of frechet, l2, linf"):
        Optimiser(SPACE, "ceid", objective="l3")
