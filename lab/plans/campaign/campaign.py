"""A CEID campaign as an adaptive plan for the procedure engine (`lab/engine.py`): references, the target,
then one unit per experiment (prepare the formulation, measure it, tell the optimiser), the next batch
asked of the optimiser as the last one ends.

Every observation is in the run log before the next experiment starts; the engine gives a campaign the
same pause, resume, abort, waiting for the operator after a failure, and `--resume LOG` as a protocol run.
"""

from __future__ import annotations

import csv
import functools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator

from ....optimiser.objectives import spectral_distance
from ....optimiser.optimiser import WAVELENGTHS, Observation, Optimiser
from ....optimiser.space import Space
from ....shared import messages as m
from ....shared.errors import BadInput
from ....shared.model import Model, read_toml, validate
from ....shared.vocab import SensorName
from ...engine import Document, Engine, Unit
from .preparation import Preparation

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


def write_results(out: Path, space: Space, objective: str, trials: list[Trial]) -> tuple[Path, Path | None]:
    """trajectory.csv (with the measuring cell, in a fleet) and best_so_far.png (when matplotlib is here)."""
    fleet = any(t.cell for t in trials)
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


class CampaignPlan:
    def __init__(self, lab: Any, spec: CampaignSpec, out_dir: str | Path, gate: Any = None) -> None:
        self.lab = lab
        self.spec = spec
        self.name = "CEID campaign"
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.space = Space.load(spec.space)
        self.trials: list[Trial] = []
        self.gate = gate  # an Approval service in approve mode (started by the caller, given the optimiser)
        self.opt: Optimiser | None = None
        self.engine: Engine | None = None
        self.target: list[float] | None = spec.target_spectrum
        self.stopped_early: str | None = None  # why the campaign ended before its budget
        self.prep = Preparation(lab, spec)

    # ----------------------------------------------------------------- the plan protocol
    def bind(self, engine: Engine) -> None:
        self.engine = self.prep.engine = engine

    def header(self) -> Document:
        return {"campaign": self.spec.model_dump(mode="json")}

    def check_log(self, start: Document) -> None:
        if "campaign" not in start:
            raise BadInput("the run log is not a campaign's (a protocol run wrote it)", field="resume")

    def size(self) -> int:
        return self.spec.budget + 2  # references, target, experiments

    def resume(self, records: list[Document]) -> None:
        """The optimiser, the target and the trials so far, from the log."""
        prior: list[Observation] = []
        self.prep.used_wells |= {r["where"] for r in records if "where" in r}  # wells a stopped run filled
        for r in records:
            if r["kind"] in ("references", "target") and "wavelengths" in r:
                self.prep.wavelengths = r["wavelengths"]
            if r["kind"] == "target":
                self.target = r["spectrum"]
            elif r["kind"] == "observation":
                prior.append(Observation(tuple(r["candidate"]), r["value"], tuple(r["spectrum"])))
        opt = self.optimiser()
        opt.resume(prior)
        for r in records:
            if r["kind"] == "decision" and r["action"] == "rejected":
                opt.exclude([tuple(c) for c in r["batch"]])
        best = float("inf")
        for i, o in enumerate(prior, start=1):
            best = min(best, o.value)
            self.trials.append(Trial(i, o.candidate, o.value, best, list(o.spectrum or ())))
        if prior:
            self._say(f"resumed with {len(prior)} observations")

    def recovered(self, records: list[Document]) -> None:
        """Nothing to rebuild: an experiment that failed is prepared afresh (a rinsed vessel, a new well)."""

    def units(self) -> Iterator[Unit]:
        yield Unit("references", "references", self.references)
        yield Unit("target", "target", self._prepare_target)
        opt = self.optimiser()
        opt.wavelengths = list(self.wavelengths)
        assert self.target is not None
        opt.set_target(self.target)
        self.lab.put(self.lab.keys.target(), m.Target(spectrum=list(self.target), wavelengths=list(self.wavelengths),
                                                      candidate=self.spec.target_formulation))
        while len(opt.history) < self.spec.budget:
            self.stopped_early = stop_reason(self.spec, opt)
            if self.stopped_early:
                self._record({"kind": "stopped_early", "reason": self.stopped_early, "trials": len(opt.history)})
                self._say(f"stopped early after {len(opt.history)} experiments: {self.stopped_early}")
                return
            batch = self._decide(opt, min(self.spec.batch, self.spec.budget - len(opt.history)))
            if not batch:
                return
            for cand in batch:
                trial = len(opt.history) + 1
                yield Unit(f"trial {trial}", "experiment", functools.partial(self._experiment, trial, cand))

    # ----------------------------------------------------------------- bench steps
    def _say(self, text: str) -> None:
        if self.engine is not None:
            self.engine.say(text)

    def _record(self, doc: Document) -> None:
        assert self.engine is not None
        self.engine.record(doc)

    @property
    def wavelengths(self) -> list[float]:
        """The sensor's channels (the published ones until it has measured)."""
        return self.prep.wavelengths or list(WAVELENGTHS)

    def prepare_and_measure(self, candidate: tuple[int, ...]) -> tuple[list[float], str]:
        return self.prep.prepare_and_measure(candidate)

    def references(self) -> None:
        """Dark and blank before the first experiment."""
        where = self.prep.references()
        self._record({"kind": "references", "where": where, "wavelengths": self.wavelengths})

    def _prepare_target(self) -> None:
        if self.target is not None:  # given as a spectrum: nothing to prepare
            return
        assert self.spec.target_formulation is not None  # CampaignSpec requires one of the two targets
        self._say(f"preparing the target {tuple(self.spec.target_formulation)}")
        self.target, where = self.prepare_and_measure(tuple(self.spec.target_formulation))
        self._record({"kind": "target", "candidate": self.spec.target_formulation, "spectrum": self.target,
                      "wavelengths": self.wavelengths, "where": where})

    def _experiment(self, trial: int, cand: tuple[int, ...]) -> None:
        opt = self.optimiser()
        assert self.target is not None
        s, where = self.prepare_and_measure(cand)
        value = spectral_distance(self.spec.objective, self.wavelengths, s, self.target)
        opt.tell(cand, value, s)
        best = min([t.value for t in self.trials] + [value])
        t = Trial(trial, cand, value, best, s)
        self.trials.append(t)
        self._record({"kind": "observation", "trial": t.trial, "candidate": list(cand), "value": value,
                      "spectrum": s, "where": where})
        self.lab.put(self.lab.keys.observation(), m.Observation(trial=t.trial, candidate=list(cand), value=value,
                                                                best=best, spectrum=s))
        self._say(trial_line(t.trial, cand, value, best))

    def optimiser(self) -> Optimiser:
        """The campaign's optimiser (made once; an Approval gate checks edits against it)."""
        if self.opt is None:
            self.opt = Optimiser(self.space, self.spec.strategy, self.spec.seed, self.spec.n_init,
                                 objective=self.spec.objective)
        return self.opt

    def _decide(self, opt: Optimiser, n: int) -> list[tuple[int, ...]]:
        """The next batch: as proposed (auto), or as the operator approved or edited it (approve)."""
        trial = len(opt.history) + 1
        while True:
            batch = opt.ask(n)
            if not batch:
                return []
            if self.gate is None:
                self.lab.put(self.lab.keys.proposal(), m.Proposal(batch=[list(b) for b in batch], trial=trial,
                                                               status="auto"))
                return batch
            self._say(f"batch for trials {trial}-{trial + len(batch) - 1} waits for approval: "
                      + "  ".join("/".join(map(str, c)) for c in batch)
                      + "  (rainbot-svc ceid approve | edit | reject)")
            assert self.engine is not None
            action, decided = self.gate.propose(trial, batch, cancelled=self.engine.abort_requested)
            self._record({"kind": "decision", "trial": trial, "action": action,
                          "proposed": [list(c) for c in batch], "batch": [list(c) for c in decided]})
            self._say(f"  {action}" + (f" with edits: {'  '.join('/'.join(map(str, c)) for c in decided)}"
                                       if decided != batch and action == "approved" else ""))
            if action == "approved":
                return decided
            opt.exclude(decided)

    # ----------------------------------------------------------------- results
    @property
    def best(self) -> Trial:
        return min(self.trials, key=lambda t: t.value)

    def write_results(self) -> tuple[Path, Path | None]:
        return write_results(self.out, self.space, self.spec.objective, self.trials)


HEADER = "trial  vR  vY  vB  vW   value    best"
