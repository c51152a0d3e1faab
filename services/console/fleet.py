"""The console's view of a fleet (`console --cells a,b` or `--all-cells`): every cell's services, run and
campaign, kept from the bus and pushed to the page as each changes (one panel per cell, an overview)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import zenoh

from ...shared import messages as m
from ...shared.errors import RainbotError
from ...shared.identity import Sender, received
from ...shared.keys import ALL_CELLS_ALIVE, PREFIX
from ...shared.registry import is_actuator

Push = Callable[[dict[str, Any]], None]


class FleetView:
    def __init__(self, cells: list[str], push: Push) -> None:
        self.wanted = list(cells)  # none: every cell on the network, as it appears
        self.push = push
        self.cells: dict[str, dict[str, Any]] = {c: self._blank() for c in cells}
        self._lock = threading.Lock()

    @staticmethod
    def _blank() -> dict[str, Any]:
        return {"services": {}, "trials": 0, "best": None, "last": None}

    def declare(self, session: zenoh.Session) -> list[Any]:
        """The fleet's subscriptions (states, campaign observations, liveliness with its history)."""
        return [session.declare_subscriber(f"{PREFIX}/*/*/state", self._on_state),
                session.declare_subscriber(f"{PREFIX}/*/ceid/observation", self._on_observation),
                session.liveliness().declare_subscriber(ALL_CELLS_ALIVE, self._on_alive, history=True)]

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return {c: self._copy(v) for c, v in self.cells.items()}

    @staticmethod
    def _copy(entry: dict[str, Any]) -> dict[str, Any]:
        """A cell's entry to hand out: its services copied too (the bus threads keep changing them)."""
        return {**entry, "services": {k: dict(s) for k, s in entry["services"].items()}}

    def _cell(self, key: str) -> str | None:
        cell = key.split("/")[1]
        return cell if not self.wanted or cell in self.wanted else None

    def _update(self, cell: str, fn: Callable[[dict[str, Any]], None]) -> None:
        with self._lock:
            entry = self.cells.setdefault(cell, self._blank())
            fn(entry)
            value = self._copy(entry)
        self.push({"type": "cell", "cell": cell, "value": value})

    def _service(self, entry: dict[str, Any], name: str) -> dict[str, Any]:
        return entry["services"].setdefault(name, {"name": name, "alive": False, "actuator": is_actuator(name)})

    def _decoded(self, sample: zenoh.Sample, kind: type[m.Message]) -> tuple[Sender, Any] | None:
        """A watched cell's sample as its sender's message (the sender named by its key: shared/identity.py),
        or None (another cell's, not a valid message, or forged)."""
        if self._cell(str(sample.key_expr)) is None:
            return None
        try:
            return received(sample.key_expr, sample.payload.to_bytes(), kind, str(sample.encoding))
        except RainbotError:
            return None

    def _on_state(self, sample: zenoh.Sample) -> None:
        got = self._decoded(sample, m.State)
        if got is None:
            return
        who, st = got
        keep = {"state", "step", "steps", "progress", "plan", "message", "item", "queue"} if who.service == "run" \
            else set()

        def apply(entry: dict[str, Any]) -> None:
            self._service(entry, who.service).update(
                alive=True, estopped=st.estopped, busy=st.busy, fault=st.fault, latched_why=st.latched_why,
                data={k: v for k, v in st.data.items() if k in keep})
        self._update(who.cell, apply)

    def _on_observation(self, sample: zenoh.Sample) -> None:
        got = self._decoded(sample, m.Observation)
        if got is None:
            return
        who, ob = got

        def apply(entry: dict[str, Any]) -> None:
            entry["trials"] += 1
            entry["best"] = ob.value if entry["best"] is None else min(entry["best"], ob.value)
            entry["last"] = {"trial": ob.trial, "candidate": ob.candidate, "value": ob.value}
        self._update(who.cell, apply)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        cell = self._cell(str(sample.key_expr))
        if cell is None or len(parts) < 4:
            return
        alive = sample.kind != zenoh.SampleKind.DELETE
        self._update(cell, lambda entry: self._service(entry, parts[3]).update(alive=alive))
