"""The CEID campaign: one coordinator for one bench or several cells (benches on one Zenoh network). A
campaign on one bench is a fleet of one. Each candidate of a batch goes to an idle cell, the cells prepare
and measure in parallel, observations come back as they complete.

    coordinator (this thread)            cell workers (a thread and a live run each, in the cell's run service)
    ask a batch (approved, in approve    take a job; the cell's run service prepares and measures it
    mode) -> queue ------------------->
                 <---------------------  observation (corrected into the frame cell's terms), or
                                         the cell lost: its job goes back to the front of the queue

- Each cell's part is a live run of that cell's run service (services/run/: `rainbot/<cell>/run`), each
  experiment one operation (`references`, `prepare`) run there, on the deck it owns, under its engine's state,
  `run-ctl`'s pause, resume and abort and its dead-man lease. The coordinator holds only the run's client token:
  if it dies, each cell finishes the experiment in hand and pauses, nothing else moves. A failed experiment waits
  for the operator on a campaign of one cell (nobody else can take its job); with several, the cell is given up
  and its job rerun by another, as for a cell that is e-stopped, aborted or whose declared services leave
  the bus. An observation arriving from a cell already given up is logged as late and not used: every
  trial is observed exactly once. With no cell left the campaign ends, resumable: `aborted` when every
  cell was aborted by an operator, `stopped` otherwise.
- Every cell measures its dark, blank and the common reference (bias.py); the first to finish is the
  frame cell, whose reading of the target formulation is the target (on one bench: its own reading,
  uncorrected).
- Approve mode: each batch waits in the ask step for the operator (approval.py, on the first cell's bus
  keys); a rejected batch's candidates are not proposed again.
- The campaign log (one, fsynced, under a lock) says which cell measured what; each cell's run service keeps
  that cell's run log, named in the campaign log. `--resume LOG` keeps every observation and
  decision, reruns the trials that were dispatched and never observed, and has every cell measure its
  references again.
"""

from __future__ import annotations

import functools
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from ....optimiser.bias import Correction
from ....optimiser.objectives import spectral_distance
from ....optimiser.optimiser import Observation, Optimiser
from ....optimiser.space import Space
from ....shared import messages as m
from ....shared.errors import BadInput, RainbotError, Refused
from ....shared.jsonlog import JsonLog
from ...engine import Aborted, Document, operator_text
from .approval import Approval
from .campaign import HEADER, CampaignSpec, Trial, stop_reason, trial_line, write_results

JOIN_S = 30.0  # how long the end waits for a cell still finishing a command


@dataclass(frozen=True)
class Job:
    trial: int
    candidate: tuple[int, ...]


class Campaign:
    """The campaign's coordinator: the optimiser, the queue of jobs, the cells' engines, the campaign log."""

    def __init__(self, labs: dict[str, Any], spec: CampaignSpec, out_dir: str | Path, log_path: str | Path,
                 say: Callable[[str], None] = print, wait_on_failure: bool | None = None) -> None:
        """`labs`: each cell's Lab, by cell name (one for a campaign on one bench). `wait_on_failure`: a cell's
        failed unit waits for the operator (default: on a campaign of one cell) instead of giving it up."""
        if not labs:
            raise BadInput("--cells: name at least one cell", field="cells")
        self.labs, self.spec, self.say = labs, spec, say
        self.wait_on_failure = len(labs) == 1 if wait_on_failure is None else wait_on_failure
        self.gate: Approval | None = None  # approve mode: the operator's say on each batch (run() starts it)
        self._wells: dict[str, set[str]] = {}  # the wells each cell filled (a resumed run's wells mode)
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.space = Space.load(spec.space)
        self.log = JsonLog(log_path)
        self.reference: tuple[int, ...] | None = (
            tuple(spec.reference) if spec.reference is not None
            else tuple(spec.target_formulation) if spec.target_formulation is not None else None)
        # The frame cell's reading of the reference is the target, or it prepares the target besides.
        self.target_is_reference = (spec.target_formulation is not None
                                    and tuple(spec.target_formulation) == self.reference)
        self.opt = Optimiser(self.space, spec.strategy, spec.seed, spec.n_init, objective=spec.objective)
        self.target: list[float] | None = spec.target_spectrum
        self.wavelengths: list[float] | None = None
        self.frame: tuple[str, list[float]] | None = None  # the frame cell and its reading of the reference
        self.corrections: dict[str, Correction] = {}
        self.trials: list[Trial] = []
        self.stopped_early: str | None = None
        self._lock = threading.Condition()
        self._queue: deque[Job] = deque()
        self._running: dict[str, Job] = {}
        self._lost: dict[str, str] = {}
        self._aborted: set[str] = set()  # cells an operator aborted (run-ctl abort, the console)
        self._finished = False
        self._next_trial = 1
        self._runs: dict[str, Any] = {}  # each cell's live run (services/run/client.py's LiveRun)
        self._workers: dict[str, threading.Thread] = {}
        self._watches: list[Any] = []

    # ----------------------------------------------------------------- the log
    def record(self, doc: Document) -> None:
        with self._lock:
            self.log.append({**doc, "ts": m.utcnow()})

    def resume(self) -> None:
        """The observations, the target and the frame from the log; dispatched, unobserved trials queued."""
        records = self.log.read()
        start = next((r for r in records if r.get("kind") == "start"), None)
        if start is None or "cells" not in start:
            raise BadInput(f"{self.log.path}: not a campaign's log (a protocol run's, or an earlier rainbot's "
                           "one-bench campaign log, which this version does not resume)", field="resume")
        prior: list[Observation] = []
        rejected: list[tuple[int, ...]] = []
        observed: set[int] = set()
        dispatched: dict[int, tuple[int, ...]] = {}
        for r in records:
            kind = r.get("kind")
            if "cell" in r and "where" in r:
                self._wells.setdefault(r["cell"], set()).add(r["where"])
            if kind == "decision" and r["action"] == "rejected":
                rejected.extend(tuple(c) for c in r["batch"])
            elif kind == "frame":
                self.frame = (r["cell"], r["spectrum"])
            elif kind == "target":
                self.target, self.wavelengths = r["spectrum"], r["wavelengths"]
            elif kind == "batch":
                dispatched.update({int(t): tuple(c) for t, c in r["trials"]})
            elif kind == "observation":
                prior.append(Observation(tuple(r["candidate"]), r["value"], tuple(r["spectrum"])))
                observed.add(int(r["trial"]))
                best = min([t.value for t in self.trials] + [r["value"]])
                self.trials.append(Trial(r["trial"], tuple(r["candidate"]), r["value"], best, r["spectrum"],
                                         r["cell"]))
        if self.target is None:  # no target yet: every cell measures its reference again, the first is the frame
            self.frame = None
        self.opt.resume(prior)
        self.opt.exclude(rejected)
        self._queue.extend(Job(t, c) for t, c in sorted(dispatched.items()) if t not in observed)
        self._next_trial = max([*dispatched, 0]) + 1
        self.say(f"resumed with {len(prior)} observations" +
                 (f"; trials {', '.join(str(j.trial) for j in self._queue)} to run again" if self._queue else ""))

    # ----------------------------------------------------------------- what cells call
    def must_prepare_target(self, cell: str) -> bool:
        """The frame cell prepares the target, when it is a formulation other than the common reference."""
        with self._lock:
            return (self.target is None and self.frame is not None and self.frame[0] == cell
                    and self.spec.target_formulation is not None and not self.target_is_reference)

    def reference_measured(self, cell: str, spectrum: list[float], where: str, wavelengths: list[float]) -> None:
        with self._lock:
            if self.frame is None:
                self.frame = (cell, list(spectrum))
                self.log.append({"kind": "frame", "cell": cell, "spectrum": spectrum, "ts": m.utcnow()})
            corr = Correction.between(self.frame[1], spectrum, cell)  # refuses a cell too far off
            self.corrections[cell] = corr
            self.log.append({"kind": "reference", "cell": cell, "candidate": list(self.reference or ()),
                             "spectrum": spectrum, "gains": list(corr.gains), "where": where, "ts": m.utcnow()})
            if self.target is None and self.frame[0] == cell and self.target_is_reference:
                self._set_target(cell, spectrum, where, wavelengths)
            self._lock.notify_all()
        self.say(f"  {cell}: common reference measured; absorbance gains "
                 + " ".join(f"{g:.3f}" for g in corr.gains))

    def target_measured(self, cell: str, spectrum: list[float], where: str, wavelengths: list[float]) -> None:
        with self._lock:
            self._set_target(cell, spectrum, where, wavelengths)
            self._lock.notify_all()

    def _set_target(self, cell: str, spectrum: list[float], where: str, wavelengths: list[float]) -> None:
        self.target, self.wavelengths = list(spectrum), list(wavelengths)
        self.log.append({"kind": "target", "cell": cell, "candidate": self.spec.target_formulation,
                         "spectrum": spectrum, "wavelengths": wavelengths, "where": where, "ts": m.utcnow()})

    def next_job(self, cell: str, cancelled: Callable[[], bool]) -> Job | None:
        """The next candidate for an idle cell (blocks); None once the campaign is over for it."""
        with self._lock:
            while True:
                if self._finished or cell in self._lost or cancelled():
                    return None
                if self._queue and (cell in self.corrections or self.reference is None) and self.target:
                    job = self._queue.popleft()
                    self._running[cell] = job
                    self.log.append({"kind": "dispatch", "trial": job.trial, "cell": cell,
                                     "candidate": list(job.candidate), "ts": m.utcnow()})
                    return job
                self._lock.wait(0.2)

    def observed(self, cell: str, job: Job, raw: list[float], where: str) -> None:
        corr = self.corrections.get(cell) or Correction.identity(len(raw))
        spectrum = corr.apply(raw)
        assert self.target is not None and self.wavelengths is not None  # jobs go out only once both are known
        value = spectral_distance(self.spec.objective, self.wavelengths, spectrum, self.target)
        with self._lock:
            if self._running.get(cell) != job or cell in self._lost:
                self.log.append({"kind": "late", "trial": job.trial, "cell": cell, "candidate": list(job.candidate),
                                 "raw": raw, "ts": m.utcnow()})
                return
            del self._running[cell]
            best = min([t.value for t in self.trials] + [value])
            self.trials.append(Trial(job.trial, job.candidate, value, best, spectrum, cell))
            self.log.append({"kind": "observation", "trial": job.trial, "cell": cell,
                             "candidate": list(job.candidate), "value": value, "spectrum": spectrum, "raw": raw,
                             "where": where, "ts": m.utcnow()})
            self.opt.tell(job.candidate, value, spectrum)
            self._lock.notify_all()
        self.labs[cell].put(self.labs[cell].keys.observation(), m.Observation(
            trial=job.trial, candidate=list(job.candidate), value=value, best=best, spectrum=spectrum))
        self.say(trial_line(job.trial, job.candidate, value, best) + (f"   {cell}" if self.is_fleet else ""))

    def cell_lost(self, cell: str, why: str, aborted: bool = False) -> None:
        """No more work for `cell`; the job it had goes to the front of the queue for another."""
        with self._lock:
            if cell in self._lost or self._finished:
                return
            self._lost[cell] = why
            if aborted:
                self._aborted.add(cell)
            job = self._running.pop(cell, None)
            if job is not None:
                self._queue.appendleft(job)
            self.log.append({"kind": "cell_lost", "cell": cell, "why": why,
                             "requeued": job.trial if job else None, "ts": m.utcnow()})
            self._lock.notify_all()
        run = self._runs.get(cell)
        if run is not None:
            run.abort()
        if self.is_fleet:
            self.say(f"  {cell} gets no more work: {why}" + (f"; trial {job.trial} goes to another cell" if job
                                                             else ""))

    # ----------------------------------------------------------------- the run
    def run(self, resume: bool = False) -> str:
        """The campaign to its end: 'done'; 'aborted' (every cell by an operator) or 'stopped' (no cell left),
        both resumable from the log; or 'interrupted' (Ctrl-C)."""
        if resume:
            self.resume()
        else:
            self.record({"kind": "start", "cells": list(self.labs), "campaign": self.spec.model_dump(mode="json")})
        try:
            if self.spec.mode == "approve":
                self.gate = Approval(next(iter(self.labs.values())).config, self.opt)
                self.gate.start()
            for cell, lab in self.labs.items():
                self._start_cell(cell, lab)
            state = self._coordinate()
        except KeyboardInterrupt:
            state = "interrupted"
        finally:
            self._finish()
        self.record({"kind": "summary", "state": state, "trials": len(self.trials), "lost": dict(self._lost),
                     "stopped_early": self.stopped_early})
        return state

    def _start_cell(self, cell: str, lab: Any) -> None:
        declared = set(lab.config.services)
        missing = sorted(declared - lab.alive())
        if missing:  # not even homed: a cell without its services takes no part
            self.cell_lost(cell, f"not running: {', '.join(missing)}")
            return

        def on_alive(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.DELETE:
                return
            try:
                name = lab.keys.service_of(str(sample.key_expr))
            except ValueError:
                return
            if name in declared:
                self.cell_lost(cell, f"{name} left the bus")

        if not self.wait_on_failure:  # a cell that waits for its operator waits out a service restarted too
            self._watches.append(lab.session.liveliness().declare_subscriber(lab.keys.all_alive, on_alive))
        t = threading.Thread(target=self._work, args=(cell, lab), name=f"cell-{cell}", daemon=True)
        self._workers[cell] = t
        t.start()

    def _work(self, cell: str, lab: Any) -> None:
        """One cell's part, as a live run of its run service: references, the common reference, the target if
        it is this cell's, then each job the queue gives it, until the campaign is over for it."""
        try:
            # It draws from the liquids' sources and fills the plate's wells (wells mode); its vessel it drains first.
            touches = [*self.spec.liquids, *([self.spec.plate] if self.spec.prepare == "wells" else [])]
            run = lab.run.live(f"CEID campaign on {cell}", wait_on_failure=self.wait_on_failure,
                               on_doc=functools.partial(self._cell_said, cell), touches=touches)
        except RainbotError as exc:
            self.cell_lost(cell, str(exc))
            return
        self._runs[cell] = run
        self.record({"kind": "cell_run", "cell": cell, "item": run.item, "run_id": run.run_id, "log": run.log})
        try:
            self._cell_part(cell, run)
        except RainbotError as exc:
            self.cell_lost(cell, str(exc), aborted=exc.code == "aborted")
        except Exception as exc:  # a bug in one cell's part must not hang the others
            self.cell_lost(cell, f"{type(exc).__name__}: {exc}")
        else:
            outcome = run.close() or {}
            if outcome.get("state") not in (None, "done"):
                self.cell_lost(cell, f"its run {outcome['state']}", aborted=outcome["state"] == "aborted")
        finally:
            if not run.ended:
                run.close(timeout=5.0)

    def _cell_part(self, cell: str, run: Any) -> None:
        spec = self.spec.model_dump(mode="json")

        def prepare(candidate: tuple[int, ...]) -> dict[str, Any]:
            return run.do({"kind": "prepare", "campaign": spec, "candidate": list(candidate)})

        ref = run.do({"kind": "references", "campaign": spec, "used_wells": sorted(self._wells.get(cell, ()))})
        self.record({"kind": "references", "cell": cell, "where": ref["where"], "wavelengths": ref["wavelengths"]})
        if self.reference is not None:
            got = prepare(self.reference)
            self.reference_measured(cell, got["spectrum"], got["where"], got["wavelengths"])
        if self.must_prepare_target(cell):
            assert self.spec.target_formulation is not None
            got = prepare(tuple(self.spec.target_formulation))
            self.target_measured(cell, got["spectrum"], got["where"], got["wavelengths"])
        while (job := self.next_job(cell, run.finished)) is not None:
            got = prepare(job.candidate)
            self.observed(cell, job, got["spectrum"], got["where"])
        if run.finished():  # an operator's abort (or the run failed) while it waited for its next job
            state = run.lab.run.item(run.item)["state"]
            raise Refused(f"its run {state}", code="aborted" if state == "aborted" else "run_ended")

    def _cell_said(self, cell: str, doc: Document) -> None:
        """What a cell's engine says (a resume, a recovery) and asks of the operator (a failure it waits on)."""
        which = cell if self.is_fleet else None
        if doc["kind"] == "say":
            self.say(f"  {which + ': ' if which else ''}{doc['text'].strip()}")
        elif doc["kind"] == "operator":
            self.say(operator_text(doc, which))

    def _usable(self) -> int:
        return sum(1 for c in self.labs if c not in self._lost)

    def _ended(self) -> str:
        """Why a campaign with no cell left ends: every cell aborted by an operator, or given up."""
        return "aborted" if self._aborted and self._aborted == set(self._lost) else "stopped"

    def _decide(self, n: int) -> list[tuple[int, ...]] | None:
        """The next batch: as proposed, or as the operator approved or edited it (approve mode; a rejected
        batch's candidates are excluded and a new one asked). None: no cell left while it waited."""
        trial = self._next_trial
        while True:
            batch = self.opt.ask(n)
            if not batch:
                return []
            if self.gate is None:
                for lab in self.labs.values():
                    lab.put(lab.keys.proposal(), m.Proposal(batch=[list(b) for b in batch], trial=trial,
                                                            status="auto"))
                return batch
            self.say(f"batch for trials {trial}-{trial + len(batch) - 1} waits for approval: "
                     + "  ".join("/".join(map(str, c)) for c in batch)
                     + "  (rainbot-svc ceid approve | edit | reject)")
            try:
                action, decided = self.gate.propose(trial, batch,
                                                    cancelled=lambda: self._finished or not self._usable())
            except Aborted:
                return None
            self.record({"kind": "decision", "trial": trial, "action": action,
                         "proposed": [list(c) for c in batch], "batch": [list(c) for c in decided]})
            self.say(f"  {action}" + (f" with edits: {'  '.join('/'.join(map(str, c)) for c in decided)}"
                                      if decided != batch and action == "approved" else ""))
            if action == "approved":
                return decided
            self.opt.exclude(decided)

    def _coordinate(self) -> str:
        with self._lock:
            while self.target is None or (self.reference is not None and not self.corrections):
                if not self._usable():
                    return self._ended()
                if self.target is None and self.frame is not None and self.frame[0] in self._lost:
                    self.say(f"  the frame cell {self.frame[0]} was lost before it measured the target: resume "
                             "to start again with the cells left")
                    return "stopped"
                self._lock.wait(0.2)
        if self.wavelengths is None:  # a target given as a spectrum: on the published channels
            self.wavelengths = list(self.opt.wavelengths)
        self.opt.wavelengths = list(self.wavelengths)
        self.opt.set_target(self.target)
        for lab in self.labs.values():
            lab.put(lab.keys.target(), m.Target(spectrum=list(self.target), wavelengths=list(self.opt.wavelengths),
                                                candidate=self.spec.target_formulation))
        while True:
            with self._lock:  # the batch in hand (a resumed run's unobserved trials first) all observed
                while self._queue or self._running:
                    if not self._usable():
                        return self._ended()
                    self._lock.wait(0.2)
                if len(self.opt.history) >= self.spec.budget:
                    return "done"
                self.stopped_early = stop_reason(self.spec, self.opt)
                if self.stopped_early:
                    self.log.append({"kind": "stopped_early", "reason": self.stopped_early,
                                     "trials": len(self.opt.history), "ts": m.utcnow()})
                    self.say(f"stopped early after {len(self.opt.history)} experiments: {self.stopped_early}")
                    return "done"
            # every cell is idle here: the optimiser is the coordinator's while it asks (and the operator decides)
            batch = self._decide(min(self.spec.batch, self.spec.budget - len(self.opt.history)))
            if batch is None:
                return self._ended()
            if not batch:
                return "done"
            with self._lock:
                jobs = [Job(self._next_trial + i, c) for i, c in enumerate(batch)]
                self._next_trial += len(jobs)
                self.log.append({"kind": "batch", "trials": [[j.trial, list(j.candidate)] for j in jobs],
                                 "ts": m.utcnow()})
                self._queue.extend(jobs)
                self._lock.notify_all()

    def _finish(self) -> None:
        with self._lock:
            self._finished = True
            self._lock.notify_all()
        deadline = time.monotonic() + JOIN_S  # a cell given up may be stuck in a call to a host gone silent
        for cell, t in self._workers.items():
            t.join(max(0.0, deadline - time.monotonic()) if cell not in self._lost else 0.5)
        for w in self._watches:
            w.undeclare()
        if self.gate is not None:
            self.gate.stop()

    # ----------------------------------------------------------------- results
    @property
    def is_fleet(self) -> bool:
        """Several cells: the table, the messages and trajectory.csv name the cell."""
        return len(self.labs) > 1

    @property
    def table_header(self) -> str:
        """The header of the trial table it prints (trial_line's, and the cell in a fleet)."""
        return HEADER + ("  cell" if self.is_fleet else "")

    @property
    def best(self) -> Trial:
        return min(self.trials, key=lambda t: t.value)

    @property
    def lost(self) -> dict[str, str]:
        return dict(self._lost)

    def write_results(self) -> tuple[Path, Path | None]:
        return write_results(self.out, self.space, self.spec.objective, sorted(self.trials, key=lambda t: t.trial),
                             fleet=self.is_fleet)
