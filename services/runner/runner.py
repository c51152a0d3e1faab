"""A protocol run over the bus: steps through the lab client, a run state machine, an append-only run log.

States: running -> (paused | waiting) -> running -> done | aborted. `pause` takes effect at the next
step boundary; a failing step (an error reply, a timeout, a lost service, an e-stop) puts the run in
`waiting` with the error shown, and only an operator's `resume` continues it: after checking that
no service is e-stopped, re-homing the gantry and clearing the pipette (a held tip is emptied into
the waste and ejected). Every completed step, and every aspiration and dispense inside a transfer,
is appended to the run log first, so `--resume LOG` continues at the next step and an interrupted
transfer moves only what has not yet reached its destination.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ...shared import messages as m
from ...shared.config import BenchConfig
from ...shared.errors import BadInput, EStopped, RainbotError, Refused
from ...shared.jsonlog import JsonLog
from ...shared.service import Context, NoArgs, Service, command
from ..pipette.transfer import book_part, clear_cone
from ..pipette.vessel import fill, rinse
from ..sensor import ryb
from . import plan
from . import protocol as p


class _Aborted(Exception):
    """The operator aborted while a step was waiting (a wait or a pause step)."""


class Runner(Service):
    name = "run"
    actuator = False

    def __init__(self, config: BenchConfig, lab: Any, proto: p.Protocol, digest: str, log_path: Path,
                 echo: Callable[[str], None] = print) -> None:
        super().__init__(config)
        self.lab, self.proto, self.digest = lab, proto, digest
        self.log = JsonLog(log_path)
        self.echo = echo
        self.run_state = "starting"
        self.step = 0  # 1-based index of the step in hand
        self.message = ""
        self.error: str | None = None
        self.results: dict[str, Any] = {}
        self.ryb_rows: list[dict[str, Any]] = []
        self._go = threading.Event()
        self._pause_req = threading.Event()
        self._abort_req = threading.Event()
        self._estopped = threading.Event()
        self._t0 = time.monotonic()

    # ----------------------------------------------------------------- bus side
    def state_data(self) -> dict[str, Any]:
        n = len(self.proto.steps)
        kind = self.proto.steps[self.step - 1].kind if 1 <= self.step <= n else None
        return {"protocol": self.proto.name, "state": self.run_state, "step": self.step, "steps": n, "kind": kind,
                "progress": round((self.step - 1 if self.run_state != "done" else n) / n, 4),
                "paused": self.run_state == "paused", "waiting_for_operator": self.run_state == "waiting",
                "pause_requested": self._pause_req.is_set(), "abort_requested": self._abort_req.is_set(),
                "message": self.message, "error": self.error, "log": str(self.log.path)}

    def halt(self) -> None:
        self._estopped.set()  # the devices stop themselves; the run waits for an operator after a reset

    @command("pause", NoArgs, motion=False)
    def pause(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """Pause at the next step boundary."""
        if self.run_state in ("done", "aborted"):
            raise Refused(f"the run is {self.run_state}", code="finished")
        self._pause_req.set()
        return self.state_data()

    @command("resume", NoArgs, motion=False)
    def resume(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """Continue a paused run, or one waiting for the operator."""
        if self.run_state not in ("paused", "waiting") and not self._pause_req.is_set():
            raise Refused(f"nothing to resume: the run is {self.run_state}", code="not_paused")
        latched = sorted(n for n, st in self.lab.status().items() if st is not None and st.actuator and st.estopped)
        if latched:
            raise Refused(f"{', '.join(latched)} still latched by the e-stop: reset first (rainbot-svc reset all), "
                          "then resume", code="latched")
        before = self.run_state
        self._pause_req.clear()
        self._go.set()
        deadline = time.monotonic() + 2.0  # the run loop wakes within 0.2 s: answer with the state it took
        while self.run_state == before and before in ("paused", "waiting") and time.monotonic() < deadline:
            time.sleep(0.02)
        return self.state_data()

    @command("abort", NoArgs, motion=False)
    def abort(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """Stop at the next step boundary (or now, if paused or waiting); the log stays resumable."""
        if self.run_state in ("done", "aborted"):
            raise Refused(f"the run is {self.run_state}", code="finished")
        self._abort_req.set()
        self._go.set()
        deadline = time.monotonic() + 2.0  # paused or waiting, it ends now: answer with the state it took
        while self.run_state in ("paused", "waiting") and time.monotonic() < deadline:
            time.sleep(0.02)
        return self.state_data()

    def _set(self, state: str, message: str = "", error: str | None = None) -> None:
        self.run_state, self.message, self.error = state, message, error
        self.publish_state()

    def _wait_for_operator(self, state: str, message: str, error: str | None = None) -> bool:
        """Block until resume (True) or abort (False)."""
        self._go.clear()
        self._set(state, message, error)
        self.echo(f"\n  [{state}] {message}" + (f"\n  error: {error}" if error else "") +
                  "\n  (rainbot-svc run-ctl resume | abort)")
        while not self._go.wait(0.2):
            if self._stop.is_set():  # the process is stopping (SIGTERM): the log stays resumable
                return False
        if self._abort_req.is_set():
            return False
        self._set("resuming", f"resumed: {message}")
        return True

    # ----------------------------------------------------------------- the run
    def execute(self, resume: bool) -> int:
        if resume:
            self._check_log()
        else:
            self.log.append({"kind": "start", "protocol": self.proto.name, "digest": self.digest,
                             "deck": self.lab.deck.snapshot(), "ts": m.utcnow()})
        done, open_steps = self._rebuild()
        n = len(self.proto.steps)
        if resume:
            self.echo(f"resuming {self.proto.name!r}: {len(done)} of {n} steps done"
                      + (f", step {min(open_steps)} interrupted" if open_steps else ""))
        self.lab.gantry.home()
        if resume:  # whatever the stop left on the cone goes to the waste first
            self._recover(min(set(range(1, n + 1)) - done, default=n))
            done, _ = self._rebuild()
        i = 1
        while i <= n:
            self.step = i
            if i in done:
                i += 1
                continue
            if self._abort_req.is_set():
                return self._finish("aborted")
            if self._pause_req.is_set() and not self._wait_for_operator("paused", f"paused before step {i}"):
                return self._finish("aborted")
            step = self.proto.steps[i - 1]
            self._set("running", f"step {i}/{n}: {step.kind}")
            self._progress(i, n, step)
            try:
                self._run_step(i, step)
            except _Aborted:
                return self._finish("aborted")
            except RainbotError as exc:
                why = "e-stop" if isinstance(exc, EStopped) or self._estopped.is_set() else "device error"
                self.log.append({"kind": "failed", "step": i, "error": str(exc), "ts": m.utcnow()})
                while True:
                    if not self._wait_for_operator("waiting", f"step {i} ({step.kind}) stopped by {why}", str(exc)):
                        return self._finish("aborted")
                    try:
                        self._recover(i)
                        break
                    except RainbotError as exc2:
                        exc = exc2
                self._rebuild()  # the tracked deck from the log: what this step already moved is not redone
                continue
            self.log.append({"kind": "done", "step": i, "ts": m.utcnow()})
            i += 1
        return self._finish("done")

    def _check_log(self) -> None:
        start = next((r for r in self.log.read() if r.get("kind") == "start"), None)
        if start is None:
            raise BadInput(f"{self.log.path}: not a run log (no start record)", field="resume")
        if start["digest"] != self.digest:
            raise BadInput(f"{self.log.path}: was written by another protocol (digest {start['digest']}, this file "
                           f"is {self.digest})", field="resume")

    def _rebuild(self) -> tuple[set[int], set[int]]:
        """The tracked deck rebuilt from the deck file and the log (done steps, then what an interrupted
        transfer already moved); returns the done steps and the interrupted ones."""
        records = self.log.read()
        cfg = self.config
        deck = self.lab.reload_deck()
        start = next(r for r in records if r.get("kind") == "start")
        deck.restore(start["deck"])  # the deck as this run found it; the log replays onto it
        done = {r["step"] for r in records if r.get("kind") == "done"}
        by_step: dict[int, list[dict[str, Any]]] = {}
        for r in records:
            if r.get("kind") in ("stage", "recovered"):
                by_step.setdefault(r["step"], []).append(r)
        self.remaining: dict[int, float] = {}
        self.results, self.ryb_rows = {}, []
        for i, step in enumerate(self.proto.steps, start=1):
            if isinstance(step, p.Transfer) and i in by_step:
                left = self._apply_stages(deck, step, by_step[i])
                if i not in done:
                    self.remaining[i] = left
            elif i in done:
                plan.book(step, deck, cfg, self.proto.vessel)
        for r in records:
            if r.get("kind") == "result" and r["step"] in done:
                self.results[r["name"]] = r["data"]
                if "ryb" in r:
                    self.ryb_rows.append(r["ryb"])
        return done, {r["step"] for r in records if r.get("kind") in ("stage", "recovered", "failed")
                      and r["step"] not in done}

    @staticmethod
    def _apply_stages(deck: Any, step: p.Transfer, records: list[dict[str, Any]]) -> float:
        """Book a transfer's logged stages; returns the volume still to move."""
        src, dst = deck.well(step.source), deck.well(step.destination)
        moved, open_ul = 0.0, 0.0
        for r in records:
            if r.get("stage") == "tip":
                deck.used_tips.add(r["tip"])
            elif r.get("stage") == "aspirated":
                open_ul = r["ul"]
            elif r.get("stage") == "dispensed":
                book_part(src, dst, r["ul"])
                moved, open_ul = moved + r["ul"], 0.0
            elif r.get("kind") == "recovered":
                # After a stop the tip went to the waste with what it held (drawn from this step's source,
                # even when the stop came before the aspiration was logged). An aspiration logged but no
                # liquid found means it reached the destination before the stop.
                discarded = r.get("discarded_ul", 0)
                if discarded > 0:
                    book_part(deck.well(r.get("source") or src.ref), deck.waste(), discarded)
                elif open_ul:
                    book_part(src, dst, open_ul)
                    moved += open_ul
                open_ul = 0.0
        return step.volume_ul - moved

    def _recover(self, step: int) -> None:
        """Before continuing after a stop: nothing e-stopped, gantry homed, no tip on the cone."""
        stopped = [n for n, st in self.lab.status().items() if st is not None and st.estopped]
        if stopped:
            raise EStopped(f"still e-stopped: {', '.join(stopped)} (rainbot-svc reset <service>)")
        self._estopped.clear()
        self.lab.gantry.home()
        cleared = clear_cone(self.lab)
        if cleared is not None:
            self.echo(f"  recovery: tip cleared into the waste ({cleared.ul:g} uL discarded)")
        self.log.append({"kind": "recovered", "step": step, "discarded_ul": cleared.ul if cleared else 0.0,
                         "source": cleared.source if cleared else "", "ts": m.utcnow()})

    def _run_step(self, i: int, step: p.Step) -> None:
        lab, vessel = self.lab, self.proto.vessel
        if isinstance(step, p.Transfer):
            volume = self.remaining.get(i, step.volume_ul)
            if volume > 1e-6:
                lab.transfer(step.source, step.destination, volume,
                             on_stage=lambda stage, **d: self.log.append({"kind": "stage", "step": i, "stage": stage,
                                                                          **d}))
        elif isinstance(step, p.Empty):
            rinse(lab, vessel, step.rinse_ul)
        elif isinstance(step, p.Fill):
            fill(lab, vessel, step.volume_ul)
        elif isinstance(step, p.Mix):
            lab.pipette.stir("seconds", step.seconds)
        elif isinstance(step, p.Wait):
            if self._abort_req.wait(step.seconds / self.config.time_scale):
                raise _Aborted
        elif isinstance(step, p.Pause):
            if not self._wait_for_operator("waiting", step.message):
                raise _Aborted
        elif isinstance(step, p.Blank):
            plan.book(step, lab.deck, self.config, vessel)  # refuses a vessel that is not clear water
            lab.sensor.dark(n=step.n)
            lab.sensor.blank(n=step.n)
        elif isinstance(step, p.ReferenceDye):
            plan.book(step, lab.deck, self.config, vessel)
            frac = plan.reference_fraction(lab.deck, lab.deck.well(vessel), step.dye)
            lab.sensor.reference_dye(step.dye, frac, n=step.n)
        elif isinstance(step, p.Measure):
            self._measure(i, step)

    def _measure(self, i: int, step: p.Measure) -> None:
        res = self.lab.sensor.measure(n=step.n, sensor=step.sensor)
        data = {k: res[k] for k in ("wavelengths", "normalised", "normalised_sd", "counts") if k in res}
        rec: dict[str, Any] = {"kind": "result", "step": i, "name": step.name, "data": data, "ts": m.utcnow()}
        line = f"  {step.name}: " + " ".join(f"{v:.3f}" for v in res["normalised"])
        if step.ryb:
            if "ryb" not in res:
                raise Refused("measure: no RYB from the sensor: run reference_dye for red, yellow and blue first",
                              code="no_dye_reference")
            deck = self.lab.deck
            expected = ryb.expected(plan.dye_volumes(deck, deck.well(self.proto.vessel)))
            err = ryb.error_pp(res["ryb"], expected)
            row = {"name": step.name, "measured": res["ryb"], "expected": expected, "error_pp": err}
            rec["ryb"] = row
            self.ryb_rows.append(row)
            line = (f"  {step.name}: measured R {res['ryb']['red']:5.1f} Y {res['ryb']['yellow']:5.1f} "
                    f"B {res['ryb']['blue']:5.1f} %   expected R {expected['red']:5.1f} Y {expected['yellow']:5.1f} "
                    f"B {expected['blue']:5.1f} %   error {max(abs(v) for v in err.values()):.2f} pp")
        self.results[step.name] = data
        self.log.append(rec)
        self.echo(line)

    @property
    def ryb_mae(self) -> float | None:
        errs = [abs(v) for r in self.ryb_rows for v in r["error_pp"].values()]
        return sum(errs) / len(errs) if errs else None

    def _progress(self, i: int, n: int, step: p.Step) -> None:
        width = 30
        filled = int(width * (i - 1) / n)
        bar = "#" * filled + "." * (width - filled)
        self.echo(f"[{bar}] {i}/{n} {step.kind}  ({time.monotonic() - self._t0:.0f} s)")

    def _finish(self, state: str) -> int:
        self.log.append({"kind": "finished", "state": state, "ts": m.utcnow()})
        self._set(state, f"{state} after {time.monotonic() - self._t0:.0f} s")
        done = sum(1 for r in self.log.read() if r.get("kind") == "done")
        self.echo(f"\n{self.proto.name}: {state}; {done} of {len(self.proto.steps)} steps done in "
                  f"{time.monotonic() - self._t0:.0f} s; log {self.log.path}")
        if not self.ryb_rows:
            return 0 if state == "done" else 3
        tol = self.proto.ryb_tolerance_pp
        mae = self.ryb_mae or 0.0
        verdict = (f"within the {tol:g} pp tolerance" if mae <= tol else
                   f"ABOVE the {tol:g} pp tolerance: check the pipetting (tips, calibration) and the references")
        self.echo(f"RYB: {len(self.ryb_rows)} measurements, mean absolute error {mae:.2f} pp, {verdict}")
        if state != "done":
            return 3
        return 0 if mae <= tol else 4  # the run finished; its check did not pass


def echo_stdout(line: str) -> None:
    """Progress lines redraw in place on a terminal; everything else (and all of it in a log) line by line."""
    if sys.stdout.isatty():
        if line.startswith("["):
            print("\r" + line.ljust(100)[:100], end="", flush=True)
            return
        print("\r" + " " * 100 + "\r", end="")
    print(line, flush=True)
