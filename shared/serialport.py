"""Opening a device's serial port, waiting a bounded time for it to appear (a pty or a USB hotplug)."""

from __future__ import annotations

import time
from pathlib import Path

import serial

from .errors import DeviceError


def open_serial(port: str, baudrate: int, what: str, timeout: float = 0.1, open_timeout: float = 10.0,
                **kw: object) -> serial.Serial:
    deadline = time.monotonic() + open_timeout
    while not Path(port).exists():
        if time.monotonic() > deadline:
            raise DeviceError(f"{what} port {port} does not exist")
        time.sleep(0.05)
    try:
        return serial.Serial(port, baudrate, timeout=timeout, **kw)
    except serial.SerialException as exc:
        raise DeviceError(f"cannot open {what} {port}: {exc}") from exc
