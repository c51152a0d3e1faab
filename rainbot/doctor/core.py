"""Steps, their outcomes, the bring-up log, and the run through them.

A step is a function registered with `@step`: it gets the Bench (the lab on the bus, the config, the person)
and returns a Result, or raises Failed with how to fix what it found. The runner says what a step will move
and asks before it runs it; it skips a step whose prerequisites have not passed, and stops at an E-STOP.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..shared import messages as m
from ..shared.config import BenchConfig
from ..shared.errors import BadInput, EStopped, RainbotError
from ..shared.jsonlog import JsonLog
from .person import NoAnswer, Person

MAX_REPEATS = 5  # a step repeated more often than this at one sitting is left failed


class Outcome(enum.StrEnum):
    PASSED = "passed"
    FAILED = "failed"
    SKIPPED = "skipped"
    UNVERIFIED = "unverified"  # nothing wrong found, but what it checks could not be checked here


@dataclass
class Result:
    outcome: Outcome
    said: str  # what it found; for a failure, how to fix it
    learned: dict[str, Any] = field(default_factory=dict)  # what it measured or wrote, and where


class Failed(RainbotError):
    """What a step found wrong, and how to fix it."""

    kind = "bring_up"

    def __init__(self, message: str, learned: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.learned = learned or {}


class Stop(Exception):
    """The bring-up ends here: the person said stop, or the bench is e-stopped."""


@dataclass
class Bench:
    """What a step works with."""

    config: BenchConfig
    config_path: Path
    lab: Any  # rainbot.lab.Lab
    person: Person

    def say(self, text: str) -> None:
        self.person.say(text)

    def ask(self, key: str, question: str, choices: list[str] | None = None, default: str | None = None) -> str:
        return self.person.ask(key, question, choices, default)

    def yes(self, key: str, question: str) -> bool:
        return self.ask(key, question, ["yes", "no"]) == "yes"

    def state_of(self, service: str, look: str = "") -> dict[str, Any]:
        """A service's state, or how to get it running (`look`: what its log would say is wrong)."""
        if service not in self.lab.alive():
            raise Failed(f"the {service} service does not answer: start it (`rainbot-svc {service}`, or its systemd "
                         f"unit) and check its log{' for ' + look if look else ''}")
        st = self.lab.state(service, timeout=5.0)
        if st is None:
            raise Failed(f"the {service} service is alive but publishes no state: check its log")
        return st.data


@dataclass(frozen=True)
class Step:
    name: str
    title: str
    moves: str  # what it moves, said before it does
    safety: bool  # the bench is not ready while this has not passed
    needs: tuple[str, ...]  # steps that must have passed first
    run: Callable[[Bench], Result]


STEPS: list[Step] = []


def step(name: str, title: str, moves: str, safety: bool = True,
         needs: tuple[str, ...] = ()) -> Callable[[Callable[[Bench], Result]], Callable[[Bench], Result]]:
    """Register a bring-up step (in the order the modules register them: the order a person follows)."""

    def register(fn: Callable[[Bench], Result]) -> Callable[[Bench], Result]:
        if any(s.name == name for s in STEPS):
            raise ValueError(f"bring-up step {name!r} registered twice")
        STEPS.append(Step(name, title, moves, safety, needs, fn))
        return fn

    return register


class Record:
    """The bring-up log: one dated line per step done, and per report (append-only, fsynced)."""

    def __init__(self, path: Path) -> None:
        self.log = JsonLog(path)

    @property
    def path(self) -> Path:
        return self.log.path

    def latest(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for r in self.log.read():
            if r.get("kind") == "step":
                out[r["step"]] = r
        return out

    def add(self, st: Step, result: Result) -> dict[str, Any]:
        rec = {"kind": "step", "ts": m.utcnow(), "step": st.name, "outcome": str(result.outcome),
               "safety": st.safety, "said": result.said, "learned": result.learned}
        self.log.append(rec)
        return rec

    def report(self, ready: bool, rows: list[dict[str, Any]]) -> None:
        self.log.append({"kind": "report", "ts": m.utcnow(), "ready": ready,
                         "steps": {r["step"]: r["outcome"] for r in rows}})


def bring_up_log(config: BenchConfig) -> Path:
    return config.path("bring-up.jsonl")


def _check_not_stopped(bench: Bench) -> None:
    latched = bench.lab.latched()
    if latched:
        raise Stop(f"the bench is e-stopped ({', '.join(latched)} latched): make it safe, `rainbot-svc reset all`, "
                   "then run the doctor again (what passed stays passed)")


def _attempt(bench: Bench, st: Step) -> Result:
    try:
        return st.run(bench)
    except Failed as exc:
        return Result(Outcome.FAILED, exc.message, exc.learned)
    except EStopped as exc:
        raise Stop(f"stopped by the e-stop in {st.name} ({exc.message}): reset (`rainbot-svc reset all`), then "
                   "run the doctor again") from None
    except NoAnswer:
        raise
    except RainbotError as exc:
        return Result(Outcome.FAILED, f"{exc.kind}: {exc.message}")


def _do(bench: Bench, st: Step) -> Result:
    bench.say(f"\n== {st.name}: {st.title}" + (" (safety)" if st.safety else ""))
    bench.say(f"   it moves: {st.moves}")
    go = bench.ask(f"{st.name}.go", "Go?", ["go", "skip", "stop"], default="go")
    if go == "stop":
        raise Stop(f"stopped by the person before {st.name}")
    if go == "skip":
        return Result(Outcome.SKIPPED, "skipped by the person")
    for _ in range(MAX_REPEATS):
        _check_not_stopped(bench)
        result = _attempt(bench, st)
        bench.say(f"   {result.outcome}: {result.said}")
        if result.outcome != Outcome.FAILED:
            return result
        again = bench.ask(f"{st.name}.again", "Repeat it (after fixing), go on to the next step, or stop?",
                          ["repeat", "next", "stop"], default="next")
        if again == "stop":
            raise Stop(f"stopped by the person after {st.name} failed")
        if again == "next":
            return result
    return result


def check_names(names: set[str]) -> list[Step]:
    """Every step, once `names` are all steps' names (refused, naming them, before anything connects or moves)."""
    from . import steps

    todo = steps()
    unknown = sorted(names - {s.name for s in todo})
    if unknown:
        raise BadInput(f"--only/--repeat: no bring-up step {', '.join(unknown)} (`rainbot-svc doctor --list`)",
                       field="only")
    return todo


def run(bench: Bench, only: set[str] | None = None, repeat: set[str] | None = None,
        log: Path | None = None) -> tuple[bool, list[dict[str, Any]]]:
    """Every step in order, or `only` those; a step that passed at an earlier sitting is kept unless `repeat`
    names it. Returns whether the bench is ready, and each step's latest record."""
    todo = check_names({*(only or ()), *(repeat or ())})
    record = Record(log or bring_up_log(bench.config))
    latest = record.latest()
    stopped: str | None = None
    for st in todo:
        if stopped or (only and st.name not in only):
            continue
        prev = latest.get(st.name)
        if prev and prev["outcome"] == Outcome.PASSED and st.name not in (repeat or ()):
            bench.say(f"\n== {st.name}: passed on {prev['ts'][:10]} (--repeat {st.name} to do it again)")
            continue
        unmet = [n for n in st.needs if latest.get(n, {}).get("outcome") != Outcome.PASSED]
        try:
            if unmet:
                result = Result(Outcome.SKIPPED, f"needs {', '.join(unmet)} to pass first")
                bench.say(f"\n== {st.name}: skipped: {result.said}")
            else:
                result = _do(bench, st)
        except Stop as exc:
            stopped = str(exc)
            bench.say(f"\nSTOPPED: {stopped}")
            continue
        latest[st.name] = record.add(st, result)
    rows = [latest.get(s.name) or {"step": s.name, "outcome": "not done", "safety": s.safety, "said": ""}
            for s in todo]
    # unverified is no failure: what this bench cannot check (a board with no read-back) does not hold it back
    ready = stopped is None and any(s.safety for s in todo) and all(
        r["outcome"] in (Outcome.PASSED, Outcome.UNVERIFIED) for r, s in zip(rows, todo, strict=True) if s.safety)
    record.report(ready, rows)
    return ready, rows


def report(rows: list[dict[str, Any]], ready: bool, log: Path) -> str:
    width = max(len(r["step"]) for r in rows)
    lines = ["", "bring-up report:"]
    for r in rows:
        mark = " (safety)" if r["safety"] else ""
        lines.append(f"  {r['step']:{width}s}  {r['outcome']:10s}{mark}  {r['said'][:160]}")
    unverified = [r["step"] for r in rows if r["outcome"] in (Outcome.UNVERIFIED, Outcome.SKIPPED, "not done")]
    if unverified:
        lines.append(f"still unverified: {', '.join(unverified)}")
    failed = [r["step"] for r in rows if r["safety"] and r["outcome"] not in (Outcome.PASSED, Outcome.UNVERIFIED)]
    lines.append("READY: every safety step passed" if ready else
                 f"NOT READY: {', '.join(failed) or 'the bring-up stopped'} must pass first")
    lines.append(f"bring-up log: {log}")
    return "\n".join(lines)
