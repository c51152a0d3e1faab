"""Simulated time: `scale` simulated seconds pass per wall second (the same scale every service honours)."""

from __future__ import annotations

import threading
import time

# Streaming simulated sensors send at most every 50 ms of wall time: at x40 a 100 ms integration would
# otherwise mean 400 readings/s, whose load (parsing, publishing, routing) delays the relay board's
# frames on a 2-core machine, and so the simulated plunger's timing.
STREAM_MIN_PERIOD_S = 0.05


class Clock:
    def __init__(self, scale: float = 1.0) -> None:
        if scale <= 0:
            raise ValueError("time scale must be > 0")
        self.scale = scale
        self._t0 = time.monotonic()

    def now(self) -> float:
        """Simulated seconds since the bench started."""
        return (time.monotonic() - self._t0) * self.scale

    def wait_until(self, t_sim: float, abort: threading.Event | None = None) -> bool:
        """Sleep until simulated time t_sim; False if `abort` was set first."""
        while True:
            left = (t_sim - self.now()) / self.scale
            if left <= 0:
                return True
            if abort is not None:
                if abort.wait(min(left, 0.05)):
                    return False
            else:
                time.sleep(min(left, 0.05))

    def sleep(self, seconds_sim: float, abort: threading.Event | None = None) -> bool:
        return self.wait_until(self.now() + seconds_sim, abort)
