"""Device time, the one clock every service and procedure reads (as klippy reads reactor.monotonic()).

On hardware one device second is one wall second. A simulated bench runs its world `scale` times
faster and every process on it is given the same scale (the `time_scale` of the simulator's [bench]
section), so no other module converts between the two: they ask this clock for the time, to wait,
and for a wall timeout.
"""

from __future__ import annotations

import threading
import time
from typing import Any


class Clock:
    def __init__(self, scale: float = 1.0) -> None:
        if not scale > 0:
            raise ValueError("time scale must be > 0")
        self.scale = scale
        self._t0 = time.perf_counter()

    @classmethod
    def of(cls, config: Any) -> Clock:
        """The clock a bench config implies: a simulated bench's time_scale, 1 on hardware (no [bench])."""
        sim = getattr(config, "devices", {}).get("bench")
        return cls(getattr(sim, "time_scale", 1.0))

    def now(self) -> float:
        """Device seconds since this clock started (monotonic)."""
        return (time.perf_counter() - self._t0) * self.scale

    def at(self, perf_counter_time: float) -> float:
        """The device time of a moment given as time.perf_counter() (e.g. when a byte arrived)."""
        return (perf_counter_time - self._t0) * self.scale

    def wall(self, seconds: float) -> float:
        """Wall seconds for `seconds` of device time (serial and bus timeouts are wall time)."""
        return seconds / self.scale

    def wait_until(self, t: float, abort: threading.Event | None = None) -> bool:
        """Sleep until device time `t`; False if `abort` was set first."""
        while True:
            left = (t - self.now()) / self.scale
            if left <= 0:
                return True
            if abort is not None:
                if abort.wait(min(left, 0.05)):
                    return False
            else:
                time.sleep(min(left, 0.05))

    def sleep(self, seconds: float, abort: threading.Event | None = None) -> bool:
        return self.wait_until(self.now() + seconds, abort)

    def precise_until(self, t: float, abort: threading.Event | None = None) -> bool:
        """As wait_until, but sleeps most of the way and spins the last 2 ms (timed relays)."""
        while True:
            left = (t - self.now()) / self.scale
            if left <= 0:
                return True
            if abort is not None and abort.is_set():
                return False
            if left > 0.003:
                (abort or threading.Event()).wait(left - 0.002)
