"""Two cells measure the same formulations: how far apart their readings are as read, and once the second is
corrected into the first's terms by the common reference (what the fleet campaign's bias correction does).
Used by tests/test_fleet_campaign.py and benchmarks/fleet.py."""

from __future__ import annotations

from typing import Any

from rainbot.lab.plans.campaign.campaign import CampaignSpec
from rainbot.optimiser.bias import Correction
from rainbot.optimiser.objectives import spectral_distance


def cross_cell_distances(frame: Any, other: Any, reference: tuple[int, ...],
                         formulations: list[tuple[int, ...]]) -> dict[tuple[int, ...], tuple[float, float]]:
    """frame, other: each cell's Lab. Each measures its references and the common reference, then each
    formulation, as a campaign's cell does (a live run of its run service, a campaign's operations); returns
    formulation -> (raw, corrected) Frechet distance between the two cells."""
    spec = CampaignSpec(target_formulation=list(reference)).model_dump(mode="json")
    runs = [lab.run.live("cross-cell distances") for lab in (frame, other)]
    try:

        def measure(run: Any, candidate: tuple[int, ...]) -> dict[str, Any]:
            return run.do({"kind": "prepare", "campaign": spec, "candidate": list(candidate)})

        for run in runs:
            run.do({"kind": "references", "campaign": spec})
        refs = [measure(run, reference)["spectrum"] for run in runs]
        corr = Correction.between(refs[0], refs[1])
        out = {}
        for c in formulations:
            a, b = (measure(run, c) for run in runs)
            wl = a["wavelengths"]
            out[c] = (spectral_distance("frechet", wl, a["spectrum"], b["spectrum"]),
                      spectral_distance("frechet", wl, a["spectrum"], corr.apply(b["spectrum"])))
        return out
    finally:
        for run in runs:
            run.close()
