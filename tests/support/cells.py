"""Two cells measure the same formulations: how far apart their readings are as read, and once the second is
corrected into the first's terms by the common reference (what the fleet campaign's bias correction does).
Used by tests/test_fleet_campaign.py and benchmarks/fleet.py."""

from __future__ import annotations

from typing import Any

from rainbot.lab.plans.campaign.campaign import CampaignSpec
from rainbot.lab.plans.campaign.preparation import Preparation
from rainbot.optimiser.bias import Correction
from rainbot.optimiser.objectives import spectral_distance


def cross_cell_distances(frame: Any, other: Any, reference: tuple[int, ...],
                         formulations: list[tuple[int, ...]]) -> dict[tuple[int, ...], tuple[float, float]]:
    """frame, other: each cell's Lab, homed. Each measures its references and the common reference, then
    each formulation; returns formulation -> (raw, corrected) Frechet distance between the two cells."""
    spec = CampaignSpec(target_formulation=list(reference))
    preps = [Preparation(lab, spec) for lab in (frame, other)]
    refs = []
    for prep in preps:
        prep.references()
        refs.append(prep.prepare_and_measure(reference)[0])
    corr = Correction.between(refs[0], refs[1])
    out = {}
    for c in formulations:
        a, b = (prep.prepare_and_measure(c)[0] for prep in preps)
        wl = preps[0].wavelengths
        out[c] = (spectral_distance("frechet", wl, a, b), spectral_distance("frechet", wl, a, corr.apply(b)))
    return out
