"""The run's states as a state machine (as Bluesky's RunEngine has one): an enumeration and the table of the
transitions allowed. The engine moves only along the table; any other move is refused with IllegalTransition,
named and logged, and the run's state stays as it was.

    idle -> starting -> running <-> paused | waiting -> resuming -> running ... -> done | aborted | failed

`idle`: the run service holds no run. A run's own life starts at `starting` (homing, clearing the cone) and ends
in one of FINISHED.
"""

from __future__ import annotations

import logging
from enum import StrEnum

from ..shared.errors import Refused

log = logging.getLogger("rainbot.engine")


class RunState(StrEnum):
    IDLE = "idle"
    STARTING = "starting"
    RUNNING = "running"
    PAUSED = "paused"  # an operator's pause (or a device fault's) at a unit boundary
    WAITING = "waiting"  # for the operator: a failed unit, a protocol's pause step, a client gone silent
    RESUMING = "resuming"  # the operator said go: recovery, then the unit again
    DONE = "done"
    ABORTED = "aborted"  # stopped on purpose (or cut short): its log is resumable
    FAILED = "failed"  # ended by an error nobody waited on (an unattended run, a live run whose client failed)


LIVE = (RunState.STARTING, RunState.RUNNING, RunState.PAUSED, RunState.WAITING, RunState.RESUMING)
HELD = (RunState.PAUSED, RunState.WAITING)  # the states a run waits in for a person
FINISHED = (RunState.DONE, RunState.ABORTED, RunState.FAILED)

S = RunState
TRANSITIONS: dict[RunState, frozenset[RunState]] = {
    S.IDLE: frozenset({S.STARTING}),
    S.STARTING: frozenset({S.RUNNING, S.PAUSED, S.WAITING, *FINISHED}),
    S.RUNNING: frozenset({S.RUNNING, S.PAUSED, S.WAITING, *FINISHED}),
    S.PAUSED: frozenset({S.RESUMING, S.ABORTED}),
    S.WAITING: frozenset({S.RESUMING, S.ABORTED}),
    S.RESUMING: frozenset({S.RUNNING, S.PAUSED, S.WAITING, *FINISHED}),
    S.DONE: frozenset(),
    S.ABORTED: frozenset(),
    S.FAILED: frozenset(),
}


class IllegalTransition(Refused):
    def __init__(self, old: RunState, new: RunState) -> None:
        allowed = ", ".join(sorted(TRANSITIONS[old])) or "none: it is final"
        super().__init__(f"the run cannot go from {old} to {new} (from {old}: {allowed})", code="illegal_transition")
        self.old, self.new = old, new


def check(old: RunState, new: RunState) -> RunState:
    """`new`, if the table allows it from `old`; else IllegalTransition (logged)."""
    if new not in TRANSITIONS[old]:
        exc = IllegalTransition(old, new)
        log.error("run state: %s", exc.message)
        raise exc
    return new
