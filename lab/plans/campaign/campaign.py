"""What a CEID campaign is asked to do (CAMPAIGN.toml: the target, the space, the budget, when to stop) and
what it gives back (the trials, their table and plot). The campaign itself, on one bench or several, is
the coordinator's (coordinator.py)."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from ....optimiser.optimiser import Optimiser
from ....optimiser.space import Space
from ....shared.model import Model, read_toml, validate
from ....shared.vocab import SensorName

UNIT_UL = 100.0


class CampaignSpec(Model):
    target_formulation: list[int] | None = Field(None, description="prepare and measure this first")
    target_spectrum: list[float] | None = None
    # A fleet campaign's common reference, measured on every cell to correct each one's bias (bias.py);
    # default: the target formulation.
    reference: list[int] | None = None
    space: str | None = None  # default: the published space
    liquids: list[str] = Field(default_factory=lambda: ["red", "yellow", "blue", "water"])
    unit_ul: float = Field(UNIT_UL, gt=0)
    objective: Literal["frechet", "l2", "linf"] = "frechet"
    strategy: Literal["ceid", "random", "grid"] = "ceid"
    budget: int = Field(24, ge=1, le=1000)
    batch: int = Field(4, ge=1, le=48)
    n_init: int = Field(8, ge=1)
    seed: int = 0
    mode: Literal["auto", "approve"] = "auto"  # approve: each batch waits for an operator (see approval.py)
    # Where each formulation is made: the stirred sensor vessel, emptied and rinsed between experiments,
    # or a fresh well of `plate` each time, read by a carriage-mounted sensor after `settle_s`.
    prepare: Literal["vessel", "wells"] = "vessel"
    vessel: str = "mix"
    plate: str = "plate"
    settle_s: float = Field(240.0, ge=0)
    rinse_ul: float = Field(1500.0, ge=0)
    stir_s: float = Field(10.0, ge=0)
    readings: int = Field(5, ge=1, le=100)
    sensor: SensorName | None = None  # default: the bench's default sensor
    # Stopping before the budget is spent: a good-enough distance, or the model's own estimate that no
    # candidate left can beat the best by more than the measurement noise (the objective's units).
    stop_at: float | None = Field(None, ge=0, description="stop once the best distance is at or below this")
    stop_noise: float | None = Field(None, gt=0, description="stop once no candidate left may beat the best by "
                                     "more than this, by the model's optimistic bound (mean - 2 sd)")

    @model_validator(mode="after")
    def _one_target(self) -> CampaignSpec:
        if (self.target_formulation is None) == (self.target_spectrum is None):
            raise ValueError("give exactly one of target_formulation or target_spectrum")
        for name in ("target_formulation", "reference"):
            units = getattr(self, name)
            if units is not None and (len(units) != len(self.liquids) or min(units) < 0):
                raise ValueError(f"{name}: {len(self.liquids)} non-negative unit counts, one per liquid "
                                 f"({', '.join(self.liquids)})")
        return self


def load_campaign(path: str | Path) -> CampaignSpec:
    return validate(CampaignSpec, read_toml(path), str(path))


@dataclass
class Trial:
    trial: int
    candidate: tuple[int, ...]
    value: float
    best: float
    spectrum: list[float]
    cell: str | None = None  # which cell measured it (a fleet campaign)


def trial_line(trial: int, candidate: tuple[int, ...], value: float, best: float) -> str:
    """One row of the table under HEADER."""
    return f"{trial:5d}  {'  '.join(f'{c:2d}' for c in candidate)}   {value:.4f}   {best:.4f}"


def stop_reason(spec: CampaignSpec, opt: Optimiser) -> str | None:
    """Why a campaign may stop before its budget, or None."""
    if not opt.history:
        return None
    best = min(o.value for o in opt.history)
    if spec.stop_at is not None and best <= spec.stop_at:
        return f"the best distance {best:.4f} is within stop_at {spec.stop_at:g}"
    if spec.stop_noise is not None:
        gain = opt.optimistic_gain()
        if gain is not None and gain <= spec.stop_noise:
            return (f"no candidate left may beat the best ({best:.4f}) by more than the noise "
                    f"{spec.stop_noise:g} (the model's optimistic bound: {max(gain, 0.0):.4f} better)")
    return None


def write_results(out: Path, space: Space, objective: str, trials: list[Trial],
                  fleet: bool = False) -> tuple[Path, Path | None]:
    """trajectory.csv (with the measuring cell, in a fleet) and best_so_far.png (when matplotlib is here)."""
    csv_path = out / "trajectory.csv"
    with csv_path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["trial", *space.names, "value", "best_so_far", *(["cell"] if fleet else [])])
        for t in trials:
            w.writerow([t.trial, *t.candidate, f"{t.value:.6f}", f"{t.best:.6f}", *([t.cell] if fleet else [])])
    png = out / "best_so_far.png"
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return csv_path, None
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot([t.trial for t in trials], [t.value for t in trials], "o", alpha=0.5, label="trial")
    ax.step([t.trial for t in trials], [t.best for t in trials], where="post", label="best so far")
    ax.set_xlabel("experiment")
    ax.set_ylabel(f"{objective} distance to target")
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return csv_path, png


HEADER = "trial  vR  vY  vB  vW   value    best"
