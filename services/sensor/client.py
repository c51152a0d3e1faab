"""The sensor's frontend in the lab client."""

from __future__ import annotations

from typing import Any


class SensorClient:
    service = "sensor"

    def __init__(self, lab: Any) -> None:
        self.lab = lab

    def _call(self, verb: str, timeout: float = 60.0, sensor: str | None = None, **args: Any) -> dict[str, Any]:
        if sensor is not None:
            args["sensor"] = sensor
        return self.lab.call(self.service, verb, timeout=timeout, **args)

    def measure(self, n: int = 5, sensor: str | None = None) -> dict[str, Any]:
        return self._call("measure", n=n, sensor=sensor)

    def blank(self, n: int = 10, sensor: str | None = None) -> dict[str, Any]:
        return self._call("blank", n=n, sensor=sensor)

    def dark(self, n: int = 10, sensor: str | None = None) -> dict[str, Any]:
        return self._call("dark", n=n, sensor=sensor)

    def reference_dye(self, dye: str, fraction: float, n: int = 10, sensor: str | None = None) -> dict[str, Any]:
        return self._call("reference_dye", dye=dye, fraction=float(fraction), n=n, sensor=sensor)
