"""The gantry's guardian path: stop the printer directly when the gantry service is dead or hung.

M112 on klippy's terminal needs no handshake (klippy acts on it as it reads it), and Moonraker's
emergency_stop overtakes anything queued; either stops the printer without the service.
"""

from __future__ import annotations

import json
import time
import urllib.request

from ...shared.errors import DeviceError
from ...shared.serialport import open_serial
from .config import GantryConfig


def halt(config) -> str:  # config: BenchConfig
    g = GantryConfig.of(config)
    if g.driver == "moonraker":
        req = urllib.request.Request(g.url.rstrip("/") + "/printer/emergency_stop", data=b"", method="POST")
        if g.api_key:
            req.add_header("X-Api-Key", g.api_key)
        deadline = time.monotonic() + 2.0
        while True:
            try:
                with urllib.request.urlopen(req, timeout=1.0) as resp:
                    json.loads(resp.read())
                return f"Moonraker emergency_stop at {g.url}"
            except (OSError, ValueError) as exc:
                if time.monotonic() > deadline:
                    raise DeviceError(f"Moonraker at {g.url} did not take the emergency stop: {exc}") from exc
                time.sleep(0.05)
    ser = open_serial(g.port, g.baudrate, "printer", timeout=0.1, open_timeout=2.0, write_timeout=1)
    try:
        ser.write(b"M112\n")
        ser.flush()
    finally:
        ser.close()
    return f"M112 written to {g.port}"
