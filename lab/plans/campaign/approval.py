"""Approve mode: each proposed batch waits on the bus for an operator's approve, edit or reject.

`rainbot-svc ceid approve | edit --index I --candidate 4,3,4,2 | reject` (or any bus client calling
`rainbot/<cell>/ceid/cmd/<verb>`). An edit replaces one candidate with another feasible, unevaluated
one and leaves the batch pending; a reject discards the batch and its candidates are not proposed again.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from pydantic import Field

from ....optimiser.optimiser import Optimiser
from ....shared import messages as m
from ....shared.config import BenchConfig
from ....shared.errors import BadInput, Refused
from ....shared.service import Context, Service, command
from ...engine import Aborted


class Decide(m.Args):
    # The proposal's version the decision was made on (a console sends it): a batch edited since is refused.
    version: int | None = Field(None, ge=0)


class Edit(Decide):
    index: int = Field(ge=0, description="position in the pending batch (0-based)")
    candidate: list[int]


def parse_candidate(text: str) -> list[int]:
    """An edit's candidate as an operator types it, "4,3,4,2" (the CLI's --candidate and the console's edit box)."""
    try:
        return [int(x) for x in str(text).split(",")]
    except ValueError:
        raise BadInput(f"--candidate: {text!r} is not comma-separated integers", field="candidate") from None


class Approval(Service):
    name = "ceid"
    actuator = False

    def __init__(self, config: BenchConfig, optimiser: Optimiser) -> None:
        super().__init__(config)
        self.opt = optimiser
        self.pending: list[tuple[int, ...]] | None = None
        self.trial = 0
        self.decided: str | None = None
        self.edits = 0
        self.version = 0  # of the proposal as published: every publication is a new one
        self._cond = threading.Condition()

    def state_data(self) -> dict[str, Any]:
        return {"mode": "approve", "pending": None if self.pending is None else [list(c) for c in self.pending],
                "trial": self.trial, "observations": len(self.opt.history), "edits": self.edits,
                "version": self.version}

    def publish(self, status: str) -> None:
        if self.session is not None and self.pending is not None:
            self.version += 1
            msg = m.Proposal(trial=self.trial, batch=[list(c) for c in self.pending], status=status,
                             version=self.version)
            self.session.put(self.keys.proposal(), m.encode(msg), encoding=m.MSGPACK)
        self.publish_state()

    def propose(self, trial: int, batch: list[tuple[int, ...]],
                cancelled: Callable[[], bool] = lambda: False) -> tuple[str, list[tuple[int, ...]]]:
        """Block until the operator decides; returns ('approved', batch as edited) or ('rejected', batch).
        `cancelled()` true (the run aborted): raises Aborted, the batch withdrawn."""
        with self._cond:
            self.pending, self.trial, self.decided, self.edits = list(batch), trial, None, 0
        self.publish("pending")
        with self._cond:
            while self.decided is None:
                self._cond.wait(0.2)
                self.check_abort()
                if cancelled():
                    self.pending = None
                    self.publish_state()
                    raise Aborted
            decided, out = self.decided, list(self.pending or [])
            self.pending = None
        self.publish_state()
        return decided, out

    def _need_pending(self, version: int | None = None) -> list[tuple[int, ...]]:
        if self.pending is None:
            raise Refused("no batch is waiting for approval", code="nothing_pending")
        if version is not None and version != self.version:
            raise Refused(f"args.version: the proposal changed (version {version} was decided on, it is now "
                          f"{self.version}): look at it again", code="stale", field="args.version")
        return self.pending

    @command("approve", Decide, motion=False)
    def approve(self, args: Decide, ctx: Context) -> dict[str, Any]:
        """Run the pending batch as it stands."""
        return self._decide("approve", "approved", args, ctx)

    @command("reject", Decide, motion=False)
    def reject(self, args: Decide, ctx: Context) -> dict[str, Any]:
        """Discard the pending batch; its candidates are not proposed again."""
        return self._decide("reject", "rejected", args, ctx)

    def _decide(self, action: str, decided: str, args: Decide, ctx: Context) -> dict[str, Any]:
        with self._cond:
            batch = self._need_pending(args.version)
            self.decided = decided
            self._cond.notify_all()
        ctx.emit("operator", action=action, batch=[list(c) for c in batch])
        return {decided: [list(c) for c in batch]}

    @command("edit", Edit, motion=False)
    def edit(self, args: Edit, ctx: Context) -> dict[str, Any]:
        """Replace one candidate of the pending batch; the batch stays pending."""
        with self._cond:
            batch = self._need_pending(args.version)
            if args.index >= len(batch):
                raise BadInput(f"args.index: the batch has {len(batch)} candidates (0..{len(batch) - 1})",
                               field="args.index")
            cand = tuple(args.candidate)
            self.opt.space.check(cand, "args.candidate")
            if not self.opt.is_new(cand):
                raise BadInput(f"args.candidate: {cand} was already evaluated", field="args.candidate")
            if cand in batch:
                raise BadInput(f"args.candidate: {cand} is already in the batch", field="args.candidate")
            batch[args.index] = cand
            self.edits += 1
        ctx.emit("operator", action="edit", index=args.index, candidate=list(cand))
        self.publish("pending")
        return {"pending": [list(c) for c in batch]}
