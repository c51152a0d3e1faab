"""`rainbot-svc replay LOG`: a past run's samples put on the bus again, under a replay cell, with their
original spacing (scaled by --speed), so a live twin redraws it. Commands, e-stops and liveliness are
never replayed: only what services published (states, events, readings, observations, the deck).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from typing import Any

from ...shared.errors import BadInput
from ...shared.keys import PREFIX, check_name
from .buslog import Record

NEVER = ("cmd", "estop", "alive")


def replayable(key: str) -> bool:
    parts = key.split("/")
    return len(parts) >= 4 and parts[0] == PREFIX and parts[2] not in NEVER and "cmd" not in parts[3:]


def replay(put: Callable[[str, bytes, str], Any], records: Iterable[Record], cell: str, speed: float = 1.0,
           sleep: Callable[[float], None] = time.sleep) -> int:
    """Put every replayable record under `rainbot/<cell>/...`, spaced as they were received; returns how many."""
    check_name("cell", cell)
    if not 0 < speed <= 1000:
        raise BadInput(f"--speed: must be in (0, 1000], got {speed:g}", field="speed")
    t0_log: int | None = None
    t0 = time.monotonic()
    n = 0
    for rec in records:
        if not replayable(rec.key):
            continue
        parts = rec.key.split("/")
        if parts[1] == cell:
            raise BadInput(f"--cell: {cell!r} is the cell this log was recorded on; replay into another (the "
                           "default is 'replay') so past and present samples never mix", field="cell")
        if t0_log is None:
            t0_log = rec.rx_ns
        wait = t0 + (rec.rx_ns - t0_log) / 1e9 / speed - time.monotonic()
        if wait > 0:
            sleep(wait)
        put("/".join([PREFIX, cell, *parts[2:]]), rec.payload, rec.encoding)
        n += 1
    return n
