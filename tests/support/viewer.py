"""What Rerun's web viewer shows, read in a real headless Chromium: its own state, from its page's handle.

The bundled viewer page keeps its Wasm handle as `window._handle`; `viewer_state()` returns the Viewer
Control API's GetStateResponse (protobuf), computed at once. It is read here by field number, as Rerun
0.41's viewer writes it (checked against the Python ViewerClient's reading of the same message):
recordings (3), each with its timelines (2: name, type, time_range start/end) and its time cursor (3:
timeline name, time); the layout's views (5: id, class, name, origin). So a test sees the newest data the
viewer has taken in, where its cursor is, and which layout it shows.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any


def _varint(b: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        c = b[i]
        i += 1
        value |= (c & 0x7F) << shift
        if c < 0x80:
            return value, i
        shift += 7


def message(b: bytes) -> dict[int, list[Any]]:
    """One protobuf message: field number -> its values (ints, or bytes for the length-delimited)."""
    out: dict[int, list[Any]] = {}
    i = 0
    while i < len(b):
        key, i = _varint(b, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _varint(b, i)
        elif wire == 2:
            n, i = _varint(b, i)
            v, i = b[i:i + n], i + n
        elif wire in (1, 5):
            width = 8 if wire == 1 else 4
            v, i = int.from_bytes(b[i:i + width], "little"), i + width
        else:
            raise ValueError(f"protobuf wire type {wire} in field {num}")
        out.setdefault(num, []).append(v)
    return out


@dataclass(frozen=True)
class Seen:
    """One look at the viewer: the newest time it holds on a timeline, where its cursor is (ns)."""

    at: float  # wall time of the look, s
    newest: int | None
    cursor: int | None
    cursor_timeline: str | None
    views: tuple[tuple[str, str], ...] = ()  # the layout's views: (class, name)

    @property
    def behind_s(self) -> float | None:
        """How far the newest data the viewer has taken in is behind now (the timeline is wall time)."""
        return None if self.newest is None else self.at - self.newest / 1e9


def _name(tl: bytes) -> str:
    return message(message(tl)[1][0])[1][0].decode()


def seen(raw: bytes, timeline: str, at: float) -> Seen:
    state = message(raw)
    views = tuple((v[2][0].decode(), v[3][0].decode()) for v in map(message, state.get(5, [])) if 2 in v and 3 in v)
    for rec in state.get(3, []):
        r = message(rec)
        newest = None
        for tl in r.get(2, []):
            t = message(tl)
            if _name(tl) == timeline and 3 in t:
                rng = message(t[3][0])
                newest = rng.get(2, rng.get(1, [None]))[0]
        cur = message(r[3][0]) if 3 in r else {}
        cursor = message(cur[3][0]).get(1, [None])[0] if 3 in cur else None
        return Seen(at, newest, cursor, _name(r[3][0]) if 3 in r else None, views)
    return Seen(at, None, None, None, views)


def look(drv: Any, timeline: str, frame: Any = None) -> Seen:
    """The viewer's state now (in `frame`, an iframe of the page, if given)."""
    if frame is not None:
        drv.switch_to.frame(frame)
    try:
        raw = drv.execute_script("return window._handle ? Array.from(window._handle.viewer_state()) : null;")
    finally:
        if frame is not None:
            drv.switch_to.default_content()
    return seen(bytes(raw or []), timeline, time.time())


def open_viewer(drv: Any, url: str, timeline: str, timeout: float = 120.0, frame: Any = None) -> float:
    """Load the page (unless it is in `frame`) and wait until the viewer holds data on `timeline`: seconds."""
    t0 = time.monotonic()
    if frame is None:
        drv.get(url)
    deadline = t0 + timeout
    while time.monotonic() < deadline:
        if look(drv, timeline, frame).newest is not None:
            return time.monotonic() - t0
        time.sleep(0.25)
    raise AssertionError(f"the viewer held no data on {timeline} within {timeout:g} s")
