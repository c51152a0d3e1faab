"""The bench's clock is the shared device clock, scaled: `scale` simulated seconds pass per wall second."""

from __future__ import annotations

from ...shared.clock import Clock

__all__ = ["STREAM_MIN_PERIOD_S", "Clock"]

# Streaming simulated sensors send at most every 50 ms of wall time: at x40 a 100 ms integration would
# otherwise mean 400 readings/s, whose load (parsing, publishing, routing) delays the relay board's
# frames on a 2-core machine, and so the simulated plunger's timing.
STREAM_MIN_PERIOD_S = 0.05
