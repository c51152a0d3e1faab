"""A fleet twin's overview: every cell's campaign (best distance), run progress and status at a glance, and
the fleet's stops and faults in one log, beside each cell's own scene (drawn by Scene under `<cell>/`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr

from .scene import TIMELINE

ALARMS = {"estop": "ERROR", "deadman": "ERROR", "fault": "WARN"}


@dataclass
class CellStatus:
    run: str = "-"
    step: str = ""
    best: float | None = None  # the best distance this cell measured
    trials: int = 0
    latched: set[str] = field(default_factory=set)
    fault: dict[str, str] = field(default_factory=dict)

    def row(self, cell: str) -> str:
        best = f"{self.best:.4f}" if self.best is not None else "-"
        stopped = ", ".join(sorted(self.latched)) or "none"
        faults = "; ".join(f"{k}: {v}" for k, v in sorted(self.fault.items())) or ""
        return f"| {cell} | {self.run} {self.step} | {self.trials} | {best} | {stopped} | {faults} |"


class Overview:
    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self.cells: dict[str, CellStatus] = {}

    def draw(self, cell: str, key: str, t_ns: int, data: Any) -> None:
        """Update the overview from one of `cell`'s samples (most change nothing here)."""
        if not isinstance(data, dict):
            return
        st = self.cells.setdefault(cell, CellStatus())
        parts = key.split("/")[2:]
        service, kind = (parts[0], "/".join(parts[1:])) if len(parts) >= 2 else ("", "")
        before = st.row(cell)
        self.rec.set_time(TIMELINE, timestamp=np.datetime64(t_ns, "ns"))
        if kind == "state" and isinstance(data.get("data"), dict):
            if data.get("estopped"):
                st.latched.add(service)
            else:
                st.latched.discard(service)
            if data.get("fault"):
                st.fault[service] = str(data["fault"])[:80]
            else:
                st.fault.pop(service, None)
            if service == "run":
                d = data["data"]
                st.run, st.step = str(d.get("state", "-")), f"{d.get('step', '')}/{d.get('steps', '')}"
                if isinstance(d.get("progress"), (int, float)):
                    self.rec.log(f"fleet/progress/{cell}", rr.Scalars(float(d["progress"])))
        elif service == "ceid" and kind == "observation" and isinstance(data.get("value"), (int, float)):
            st.best = min(float(data["value"]), st.best if st.best is not None else float("inf"))
            st.trials += 1
            self.rec.log(f"fleet/best/{cell}", rr.Scalars(st.best))
        elif kind == "event" and data.get("kind") in ALARMS:
            self.rec.log("fleet/events", rr.TextLog(f"[{cell}/{data.get('service', service)}] {data['kind']}: "
                                                    f"{str(data.get('data', ''))[:200]}", level=ALARMS[data["kind"]]))
        if st.row(cell) != before:
            self._status()

    def _status(self) -> None:
        lines = ["| cell | run | trials | best | e-stopped | faults |", "|---|---|---|---|---|---|"]
        lines += [st.row(cell) for cell, st in sorted(self.cells.items())]
        self.rec.log("fleet/status", rr.TextDocument("\n".join(lines), media_type="text/markdown"))
