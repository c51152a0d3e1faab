"""The plots and the event log, gathered and sent once a second as one chunk an entity.

Rerun's web viewer takes in what it is sent chunk by chunk, and on a slow renderer (a laptop without a GPU,
a phone, software WebGL) a few dozen chunks a second is all it keeps up with. A stream to a viewer is cut
into chunks every few hundred milliseconds per entity, so a dozen plot lines and an event log, each updated
many times a second, would leave the viewer further behind each minute. Rows gathered here keep their own
times: the plots show every point drawn, each at most a second after it happened; the scene's 3D transforms
go out at once.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import rerun as rr

GATHER_S = 1.0


class Gathered:
    def __init__(self, rec: Any, timeline: str) -> None:
        self.rec, self.timeline = rec, timeline
        self.scalars: dict[str, list[tuple[int, list[float]]]] = {}
        self.texts: dict[str, list[tuple[int, str, str]]] = {}
        self.sent_ns: int | None = None

    def scalar(self, path: str, t_ns: int, values: list[float]) -> None:
        self.scalars.setdefault(path, []).append((t_ns, values))

    def text(self, path: str, t_ns: int, text: str, level: str) -> None:
        self.texts.setdefault(path, []).append((t_ns, text, level))

    def due(self, now_ns: int) -> bool:
        if self.sent_ns is None:
            self.sent_ns = now_ns
        return now_ns - self.sent_ns >= GATHER_S * 1e9

    def send(self, now_ns: int) -> None:
        """Everything gathered, one chunk an entity."""
        self.sent_ns = now_ns
        for path, rows in self.scalars.items():
            flat = np.array([v for _, values in rows for v in values], float)
            self.rec.send_columns(path, indexes=[self._times(rows)],
                                  columns=rr.Scalars.columns(scalars=flat).partition([len(v) for _, v in rows]))
        for path, lines in self.texts.items():
            self.rec.send_columns(path, indexes=[self._times(lines)], columns=rr.TextLog.columns(
                text=[t for _, t, _ in lines], level=[lv for _, _, lv in lines]))
        self.scalars, self.texts = {}, {}

    def _times(self, rows: list[Any]) -> rr.TimeColumn:
        return rr.TimeColumn(self.timeline, timestamp=np.array([r[0] for r in rows], dtype="datetime64[ns]"))
