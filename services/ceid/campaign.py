"""A CEID campaign over the bus: prepare each formulation in the mixing vessel, measure, learn, repeat.

Every observation is appended (and flushed to disk) to the campaign log before the next experiment
starts, so `--resume LOG` continues without repeating one.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from ...shared import messages as m
from ...shared.jsonlog import JsonLog
from ...shared.model import Model, read_toml, validate
from ..pipette import vessel
from ..pipette.transfer import clear_cone
from .approval import Proposal
from .objectives import spectral_distance
from .optimiser import WAVELENGTHS, Observation, Optimiser
from .space import Space

UNIT_UL = 100.0
BLANK_UL = 1300.0  # water for the blank: the largest formulation's volume


class CampaignSpec(Model):
    target_formulation: list[int] | None = Field(None, description="prepare and measure this first")
    target_spectrum: list[float] | None = None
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
    vessel: str = "mix"
    rinse_ul: float = Field(1500.0, ge=0)
    stir_s: float = Field(10.0, ge=0)
    readings: int = Field(5, ge=1, le=100)


def load_campaign(path: str | Path) -> CampaignSpec:
    return validate(CampaignSpec, read_toml(path), str(path))


@dataclass
class Trial:
    trial: int
    candidate: tuple[int, ...]
    value: float
    best: float
    spectrum: list[float]


class Campaign:
    def __init__(self, lab: Any, spec: CampaignSpec, out_dir: str | Path, log_path: str | Path | None = None,
                 echo: Any = print, gate: Any = None) -> None:
        self.lab = lab
        self.spec = spec
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.log = JsonLog(log_path or self.out / "campaign.jsonl")
        self.space = Space.load(spec.space)
        self.echo = echo
        self.trials: list[Trial] = []
        self.gate = gate  # an Approval service in approve mode (started by the caller, given the optimiser)
        self.opt: Optimiser | None = None

    # ----------------------------------------------------------------- bench steps
    def _rinse(self) -> None:
        vessel.rinse(self.lab, self.spec.vessel, self.spec.rinse_ul)

    def prepare_and_measure(self, candidate: tuple[int, ...]) -> list[float]:
        self._rinse()
        for liquid, units in zip(self.spec.liquids, candidate, strict=True):
            if units > 0:
                self.lab.transfer(liquid, self.spec.vessel, units * self.spec.unit_ul)
        self.lab.pipette.stir("seconds", self.spec.stir_s)
        return self.lab.sensor.measure(n=self.spec.readings)["normalised"]

    def references(self) -> None:
        """Dark and blank (water in the vessel) before the first experiment."""
        vessel.drain(self.lab, self.spec.vessel)
        vessel.fill(self.lab, self.spec.vessel, BLANK_UL)
        self.lab.sensor.dark(n=self.spec.readings)
        self.lab.sensor.blank(n=self.spec.readings)

    # ----------------------------------------------------------------- the loop
    def run(self) -> list[Trial]:
        spec = self.spec
        records = self.log.read()
        target = spec.target_spectrum
        prior: list[Observation] = []
        for r in records:
            if r["kind"] == "target":
                target = r["spectrum"]
            elif r["kind"] == "observation":
                prior.append(Observation(tuple(r["candidate"]), r["value"], tuple(r["spectrum"])))
        self.lab.gantry.home()
        held = clear_cone(self.lab)  # a stopped campaign may have left a tip on the cone
        if held is not None:
            self.echo(f"a tip was left on the cone: cleared into the waste ({held:g} uL)")
        if not records:
            self.references()
        if target is None:
            if spec.target_formulation is None:
                raise ValueError("campaign needs target_spectrum or target_formulation")
            self.echo(f"preparing the target {tuple(spec.target_formulation)}")
            target = self.prepare_and_measure(tuple(spec.target_formulation))
            self.log.append({"kind": "target", "candidate": spec.target_formulation, "spectrum": target,
                             "ts": m.utcnow()})
        opt = self.optimiser()
        opt.set_target(target)
        opt.resume(prior)
        for r in records:
            if r["kind"] == "decision" and r["action"] == "rejected":
                opt.exclude([tuple(c) for c in r["batch"]])
        best = float("inf")
        for i, o in enumerate(prior, start=1):
            best = min(best, o.value)
            self.trials.append(Trial(i, o.candidate, o.value, best, list(o.spectrum or ())))
        if prior:
            self.echo(f"resumed with {len(prior)} observations from {self.log.path}")
        while len(opt.history) < spec.budget:
            batch = self._decide(opt, min(spec.batch, spec.budget - len(opt.history)))
            if not batch:
                break
            for cand in batch:
                s = self.prepare_and_measure(cand)
                value = spectral_distance(spec.objective, WAVELENGTHS, s, target)
                opt.tell(cand, value, s)
                best = min(best, value)
                t = Trial(len(opt.history), cand, value, best, s)
                self.trials.append(t)
                self.log.append({"kind": "observation", "trial": t.trial, "candidate": list(cand), "value": value,
                                 "spectrum": s, "ts": m.utcnow()})
                self.lab.put(self.lab.keys.observation(), ObservationMsg(trial=t.trial, candidate=list(cand),
                                                                        value=value, best=best, spectrum=s))
                self.echo(f"{t.trial:5d}  {'  '.join(f'{c:2d}' for c in cand)}   {value:.4f}   {best:.4f}")
        return self.trials

    def optimiser(self) -> Optimiser:
        """The campaign's optimiser (made once; an Approval gate checks edits against it)."""
        if self.opt is None:
            self.opt = Optimiser(self.space, self.spec.strategy, self.spec.seed, self.spec.n_init)
        return self.opt

    def _decide(self, opt: Optimiser, n: int) -> list[tuple[int, ...]]:
        """The next batch: as proposed (auto), or as the operator approved or edited it (approve)."""
        trial = len(opt.history) + 1
        while True:
            batch = opt.ask(n)
            if not batch:
                return []
            if self.gate is None:
                self.lab.put(self.lab.keys.proposal(), Proposal(batch=[list(b) for b in batch], trial=trial,
                                                               status="auto"))
                return batch
            self.echo(f"batch for trials {trial}-{trial + len(batch) - 1} waits for approval: "
                      + "  ".join("/".join(map(str, c)) for c in batch)
                      + "  (rainbot-svc ceid approve | edit | reject)")
            action, decided = self.gate.propose(trial, batch)
            self.log.append({"kind": "decision", "trial": trial, "action": action, "proposed": [list(c) for c in batch],
                             "batch": [list(c) for c in decided], "ts": m.utcnow()})
            self.echo(f"  {action}" + (f" with edits: {'  '.join('/'.join(map(str, c)) for c in decided)}"
                                       if decided != batch and action == "approved" else ""))
            if action == "approved":
                return decided
            opt.exclude(decided)

    @property
    def best(self) -> Trial:
        return min(self.trials, key=lambda t: t.value)

    def write_results(self) -> tuple[Path, Path | None]:
        csv_path = self.out / "trajectory.csv"
        with csv_path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["trial", *self.space.names, "value", "best_so_far"])
            for t in self.trials:
                w.writerow([t.trial, *t.candidate, f"{t.value:.6f}", f"{t.best:.6f}"])
        png = self.out / "best_so_far.png"
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            return csv_path, None
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot([t.trial for t in self.trials], [t.value for t in self.trials], "o", alpha=0.5, label="trial")
        ax.step([t.trial for t in self.trials], [t.best for t in self.trials], where="post", label="best so far")
        ax.set_xlabel("experiment")
        ax.set_ylabel(f"{self.spec.objective} distance to target")
        ax.legend()
        fig.tight_layout()
        fig.savefig(png, dpi=120)
        plt.close(fig)
        return csv_path, png


class ObservationMsg(m.Message):
    trial: int
    candidate: list[int]
    value: float
    best: float
    spectrum: list[float]


HEADER = "trial  vR  vY  vB  vW   value    best"
