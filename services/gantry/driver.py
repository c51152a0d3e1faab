"""The one interface both printer drivers (Klipper tty, Moonraker HTTP) implement."""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable

from ...shared.errors import DeviceError

Traffic = Callable[[str, str], None]  # (direction "tx" | "rx", line)


class PrinterDriver(ABC):
    def __init__(self) -> None:
        self.on_traffic: Traffic | None = None
        self.state = "unknown"

    def _log(self, direction: str, line: str) -> None:
        if self.on_traffic is not None:
            self.on_traffic(direction, line)

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    @abstractmethod
    def run(self, lines: list[str], timeout: float) -> list[str]:
        """Send G-code lines in order; return the info lines. A `!!` fails it with Klipper's message."""

    @abstractmethod
    def emergency_stop(self) -> None:
        """Halt now, from any thread, ahead of anything queued."""

    @abstractmethod
    def printer_state(self) -> str:
        """ready | startup | shutdown | error."""

    @abstractmethod
    def position(self) -> tuple[float, float, float]:
        """The last commanded position (M114 / toolhead.position)."""

    @abstractmethod
    def _restart(self) -> None:
        """Ask for a firmware restart (does not wait)."""

    def firmware_restart(self, timeout: float = 30.0) -> None:
        """FIRMWARE_RESTART, then wait until the printer reports Ready."""
        self._restart()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            time.sleep(0.1)
            try:
                if self.printer_state() == "ready":
                    return
            except DeviceError:
                continue  # not answering while it restarts
        raise DeviceError(f"printer not Ready within {timeout:g} s after FIRMWARE_RESTART")


def make_driver(cfg) -> PrinterDriver:  # cfg: GantryConfig
    if cfg.driver == "moonraker":
        from .moonraker import MoonrakerDriver

        return MoonrakerDriver(cfg.url, cfg.api_key)
    from .klipper import KlipperDriver

    return KlipperDriver(cfg.port, cfg.baudrate)
