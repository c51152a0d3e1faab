"""What every colour-sensor driver offers the sensor service: readings pushed, the light switched."""

from __future__ import annotations

import logging
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable

from ...shared.errors import DeviceError
from .reading import Reading

log = logging.getLogger(__name__)


class SensorDriver(ABC):
    name: str = "sensor"
    integrations: int = 1  # per reading (the AS7341's six ADCs read its ten channels in two)
    min_period_ms: float = 0.0  # the device's own floor between readings (the GY-33 sends ~10 Hz at most)

    def __init__(self) -> None:
        self.on_reading: Callable[[Reading], None] | None = None
        self.bad_frames = 0
        self.last_error: str | None = None
        self.seen_integration_ms: float | None = None  # what the last reading says the device did
        # What the chip said it is at open (its identity register), or why nothing can be read: the bring-up shows it
        self.identity = "no identity register"

    @property
    def reading_s(self) -> float:
        """Device seconds between two readings of the stream: the last reading's integration, or the driver's
        own setting before the first (a bridge, which keeps its settings itself: a second)."""
        ms = self.seen_integration_ms or getattr(self, "integration_ms", 1000.0)
        return self.integrations * max(ms, self.min_period_ms) / 1000

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    @abstractmethod
    def light(self, on: bool) -> None:
        """The sensor's illumination (off for a dark reference)."""

    @abstractmethod
    def stream(self, on: bool) -> None:
        """Push readings to `on_reading` at the sensor's own rate."""

    def _bad(self, why: str) -> None:
        """A bad frame or failed read: counted, kept as last_error, logged (the first 10, then every 100th)."""
        self.bad_frames += 1
        self.last_error = why
        if self.bad_frames <= 10 or self.bad_frames % 100 == 0:
            log.warning("%s: bad frame #%d: %s", self.name, self.bad_frames, why)

    def _emit(self, r: Reading) -> None:
        self.seen_integration_ms = r.integration_ms
        if self.on_reading:
            self.on_reading(r)


class PolledSensor(SensorDriver):
    """An I2C chip has no stream of its own: a thread reads it back to back while streaming is on."""

    def __init__(self) -> None:
        super().__init__()
        self._streaming = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @abstractmethod
    def read(self) -> Reading:
        """One complete reading (waits for the integration)."""

    def stream(self, on: bool) -> None:
        if on and self._thread is None:
            self._thread = threading.Thread(target=self._poll, name=f"{self.name}-poll", daemon=True)
            self._thread.start()
        (self._streaming.set if on else self._streaming.clear)()

    def _poll(self) -> None:
        while not self._stop.is_set():
            if not self._streaming.wait(0.1):
                continue
            try:
                self._emit(self.read())
            except (DeviceError, OSError) as exc:  # counted and reported; the next read retries
                self._bad(str(exc))
                self._stop.wait(0.2)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
            self._thread = None
