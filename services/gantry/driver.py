"""The one interface both printer drivers (Klipper's terminal, Moonraker's HTTP API) implement."""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ...shared.errors import DeviceError

Traffic = Callable[[str, str], None]  # (direction "tx" | "rx", line)


@dataclass(frozen=True)
class PrinterSetup:
    """What the printer's own configuration says about its axes and homing (from RAINBOT_REPORT, or
    Moonraker's configfile status): the facts the gantry checks before it homes or moves."""

    axis_minimum: tuple[float, float, float]
    axis_maximum: tuple[float, float, float]
    z_homing_positive_dir: bool | None
    z_position_endstop: float | None
    z_endstop_pin: str | None
    homing_override: str | None  # the override's gcode, or None without one
    safe_z_home: bool
    respond: bool
    # [printer]'s max_velocity, max_accel, square_corner_velocity: what a SET_VELOCITY_LIMIT is undone to
    # (None: an older rainbot.cfg's report, without them)
    motion_limits: tuple[float, float, float] | None = None

    @classmethod
    def from_status(cls, toolhead: dict[str, Any], settings: dict[str, Any]) -> PrinterSetup:
        """From klippy's status objects (toolhead, configfile.settings), as Moonraker serves them."""
        z = settings.get("stepper_z", {})
        ho = settings.get("homing_override")
        return cls(tuple(float(v) for v in toolhead["axis_minimum"][:3]),  # type: ignore[arg-type]
                   tuple(float(v) for v in toolhead["axis_maximum"][:3]),  # type: ignore[arg-type]
                   z.get("homing_positive_dir"), _float(z.get("position_endstop")), z.get("endstop_pin"),
                   None if ho is None else str(ho.get("gcode", "")), "safe_z_home" in settings, "respond" in settings,
                   _motion(settings.get("printer", {})))

    @classmethod
    def from_report(cls, report: dict[str, Any]) -> PrinterSetup:
        """From the JSON the RAINBOT_REPORT macro (deploy/klipper/rainbot.cfg) prints."""
        return cls(tuple(float(v) for v in report["axis_minimum"][:3]),  # type: ignore[arg-type]
                   tuple(float(v) for v in report["axis_maximum"][:3]),  # type: ignore[arg-type]
                   report.get("z_homing_positive_dir"), _float(report.get("z_position_endstop")),
                   report.get("z_endstop_pin"), report.get("homing_override"), bool(report.get("safe_z_home")),
                   bool(report.get("respond")), _motion(report.get("printer") or {}))


def _motion(printer: dict[str, Any]) -> tuple[float, float, float] | None:
    try:
        return (float(printer["max_velocity"]), float(printer["max_accel"]),
                float(printer.get("square_corner_velocity", 5.0)))
    except (KeyError, TypeError, ValueError):
        return None


def _float(v: Any) -> float | None:
    return None if v is None else float(v)


class PrinterDriver(ABC):
    def __init__(self) -> None:
        self.on_traffic: Traffic | None = None
        self.state = "unknown"  # the printer's: ready | startup | shutdown | error
        self.state_why = ""  # the printer's own words for a shutdown (its message's first line)
        self._shut = False  # a shutdown this driver caused or saw: it stands until a restart begins
        self.estop_report: dict[str, Any] | None = None  # how the last emergency stop reached the printer
        self.quiet = False  # True while the link is checked: those lines are not the bench's G-code traffic

    STATES = ("ready", "startup", "shutdown", "error")  # what printer_state() returns

    @staticmethod
    def xyz(values: Any, where: str) -> tuple[float, float, float]:
        """A position the printer reported: three finite numbers, or a DeviceError saying where it came from."""
        try:
            x, y, z = (float(v) for v in values)
        except (TypeError, ValueError):
            raise DeviceError(f"{where}: not three numbers: {str(values)[:80]}") from None
        if not all(math.isfinite(v) for v in (x, y, z)):
            raise DeviceError(f"{where}: not finite: {x}, {y}, {z}")
        return x, y, z

    def saw(self, state: str, why: str = "") -> str:
        """Note a state the printer reported; returns the state as it stands. A shutdown this driver caused or
        saw stands until a restart begins (`startup`): a read that raced the stop (Moonraker answers `ready`
        for a few ms after emergency_stop returns) never clears it."""
        if state == "shutdown":
            if not self._shut or not self.state_why:  # the first reason given stands (ours comes second)
                self.state_why = why
            self._shut = True
        elif state == "startup":
            self._shut, self.state_why = False, ""
        elif self._shut:
            return self.state
        self.state = state
        return state

    def _log(self, direction: str, line: str) -> None:
        if self.on_traffic is not None and not self.quiet:
            self.on_traffic(direction, line)

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    @abstractmethod
    def run(self, lines: list[str], timeout: float) -> list[str]:
        """Send G-code lines in order, each answered within `timeout` wall seconds; returns the info lines.
        A `!!` fails it with Klipper's message."""

    @abstractmethod
    def emergency_stop(self) -> None:
        """Halt now, from any thread, ahead of anything queued; never blocks the caller."""

    @abstractmethod
    def printer_state(self) -> str:
        """ready | startup | shutdown | error, as the printer reports it now."""

    @abstractmethod
    def position(self) -> tuple[float, float, float]:
        """The last commanded position (M114 / toolhead.position)."""

    @abstractmethod
    def setup(self) -> PrinterSetup | None:
        """The printer's axis limits and homing setup; None when it cannot say (rainbot.cfg missing)."""

    @abstractmethod
    def _restart(self) -> None:
        """Ask for a firmware restart (does not wait)."""

    def firmware_restart(self, timeout: float = 60.0) -> None:
        """FIRMWARE_RESTART, then wait until the printer reports Ready."""
        self._restart()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if self.printer_state() == "ready":
                    return
            except DeviceError:
                pass  # not answering while it restarts
            time.sleep(0.1)
        raise DeviceError(f"printer not Ready within {timeout:g} s after FIRMWARE_RESTART")


def make_driver(cfg) -> PrinterDriver:  # cfg: GantryConfig
    if cfg.driver == "moonraker":
        from .moonraker import MoonrakerDriver

        return MoonrakerDriver(cfg.url, cfg.api_key)
    from .klipper import KlipperDriver

    return KlipperDriver(cfg.port, cfg.baudrate)
