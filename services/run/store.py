"""The run service's queue and history (as Bluesky's queue server keeps its plan queue and history): every
run submitted waits in the queue, one at a time is current, and each that ended goes to the history with how
it ended. All of it in one file beside the run logs (`queue.json`), replaced whole on every change, so a
crash or a restart loses nothing: a run that was current when the service died is held again at its next start.
"""

from __future__ import annotations

import threading
import uuid
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError

from ...shared import messages as m
from ...shared.errors import BadInput, Refused, from_validation
from ...shared.jsonlog import write_json_atomic
from ...shared.model import Model

ItemState = Literal["queued", "running", "done", "aborted", "failed", "removed"]
BRIEF = ("item", "kind", "name", "state", "submitted", "started", "ended", "run_id", "log", "error", "resumable",
         "note", "source")


class Item(Model):
    """One run the service was asked for: a protocol (its steps, given whole) or a live run (a client's
    operations, one at a time), queued, running or ended."""

    item: str = Field(default_factory=lambda: uuid.uuid4().hex[:10])
    kind: Literal["protocol", "live"]
    name: str = Field(min_length=1, max_length=200)
    submitted: str = Field(default_factory=m.utcnow)
    log: str  # the run log, on the service's host
    resume: bool = False  # continue the run this log records
    protocol: dict[str, Any] | None = None  # a protocol run's steps (lab/plans/protocol/protocol.py's model)
    digest: str | None = None
    source: str = ""  # the file it came from, as the submitter named it
    wait_on_failure: bool = True
    client: str | None = None  # a live run: its client's liveliness token (Keys.run_client)
    touches: list[str] | None = None  # a live run: the wells it said it will use (None: every well)
    run_id: str | None = None
    state: ItemState = "queued"
    started: str | None = None
    ended: str | None = None
    error: str | None = None
    ryb: dict[str, Any] | None = None  # a protocol's RYB check, from its log
    resumable: bool = False  # ended short: `rainbot-svc run --resume` continues it
    note: str = ""

    def brief(self) -> dict[str, Any]:
        return self.model_dump(mode="json", include=set(BRIEF))


class Store:
    """The queue, the current run and the history, persisted together."""

    def __init__(self, folder: Path, keep: int) -> None:
        self.folder, self.keep = folder, keep
        self.path = folder / "queue.json"
        self.queue: list[Item] = []
        self.current: Item | None = None
        self.history: list[Item] = []  # newest first
        self.held = False  # the queue does not start its next run until `start`
        self.lock = threading.RLock()
        self.changed = threading.Condition(self.lock)

    def load(self) -> None:
        """The file as the service left it (none: an empty queue). A file that does not read is refused, naming
        it: nothing in it is dropped unseen."""
        if not self.path.exists():
            return
        import json

        try:
            data = json.loads(self.path.read_text())
            self.queue = [Item.model_validate(i) for i in data.get("queue", [])]
            self.current = Item.model_validate(data["current"]) if data.get("current") else None
            self.history = [Item.model_validate(i) for i in data.get("history", [])]
            self.held = bool(data.get("held", False))
        except (ValueError, KeyError, AttributeError, TypeError) as exc:
            why = from_validation(exc).message if isinstance(exc, ValidationError) else str(exc)
            raise BadInput(f"{self.path}: the run queue's file does not read ({why}): move it aside to start with "
                           "an empty queue (the run logs beside it are untouched)", field="queue") from exc

    def save(self) -> None:
        with self.lock:
            del self.history[self.keep:]  # the oldest forgotten (their logs stay)
            data = {"queue": [i.model_dump(mode="json") for i in self.queue],
                    "current": self.current.model_dump(mode="json") if self.current else None,
                    "history": [i.model_dump(mode="json") for i in self.history],
                    "held": self.held}
            write_json_atomic(self.path, data)
            self.changed.notify_all()

    # ----------------------------------------------------------------- the queue's verbs
    def add(self, item: Item, at: int | None = None) -> int:
        with self.lock:
            pos = len(self.queue) if at is None else max(0, min(at, len(self.queue)))
            self.queue.insert(pos, item)
            self.save()
            return pos

    def queued(self, item_id: str) -> Item:
        for it in self.queue:
            if it.item == item_id:
                return it
        where = self.find(item_id)
        if where is not None:
            raise Refused(f"item {item_id} is not queued: it is {where.state}", code="not_queued", field="item")
        raise BadInput(f"item: no run {item_id!r} in the queue (rainbot-svc queue lists them)", field="item")

    def remove(self, item_id: str, why: str = "removed from the queue") -> Item:
        with self.lock:
            it = self.queued(item_id)
            self.queue.remove(it)
            done = it.model_copy(update={"state": "removed", "ended": m.utcnow(), "note": why})
            self.history.insert(0, done)
            self.save()
            return done

    def move(self, item_id: str, to: int) -> int:
        with self.lock:
            it = self.queued(item_id)
            self.queue.remove(it)
            pos = max(0, min(to, len(self.queue)))
            self.queue.insert(pos, it)
            self.save()
            return pos

    def clear(self) -> int:
        with self.lock:
            n = len(self.queue)
            for it in self.queue:
                self.history.insert(0, it.model_copy(update={"state": "removed", "ended": m.utcnow(),
                                                            "note": "the queue was cleared"}))
            self.queue.clear()
            self.save()
            return n

    def take(self) -> Item | None:
        """The next run, now current (None: nothing queued, the queue held, or a run current)."""
        with self.lock:
            if self.current is not None or self.held or not self.queue:
                return None
            it = self.queue.pop(0)
            self.current = it.model_copy(update={"state": "running", "started": m.utcnow()})
            self.save()
            return self.current

    def finish(self, state: ItemState, **update: Any) -> Item:
        """The current run ended: to the history."""
        with self.lock:
            assert self.current is not None
            done = self.current.model_copy(update={"state": state, "ended": m.utcnow(), **update})
            self.current = None
            self.history.insert(0, done)
            self.save()
            return done

    def find(self, ref: str) -> Item | None:
        """A run by its item id, its run id, or its log's path."""
        with self.lock:
            for it in [*([self.current] if self.current else []), *self.queue, *self.history]:
                if ref in (it.item, it.run_id) or (it.log and Path(it.log) == Path(ref)):
                    return it
            return None

    def brief(self) -> dict[str, Any]:
        with self.lock:
            return {"current": self.current.brief() if self.current else None,
                    "queue": [i.brief() for i in self.queue], "held": self.held}
