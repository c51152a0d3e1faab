"""The sensor's frontend in the lab client."""

from __future__ import annotations

from typing import Any


class SensorClient:
    service = "sensor"

    def __init__(self, lab: Any) -> None:
        self.lab = lab

    def _call(self, verb: str, timeout: float = 60.0, **args: Any) -> dict[str, Any]:
        return self.lab.call(self.service, verb, timeout=timeout, **args)

    def measure(self, n: int = 5, sensor: str = "as7341") -> dict[str, Any]:
        return self._call("measure", n=n, sensor=sensor)

    def blank(self, n: int = 10, sensor: str = "as7341") -> dict[str, Any]:
        return self._call("blank", n=n, sensor=sensor)

    def dark(self, n: int = 10, sensor: str = "as7341") -> dict[str, Any]:
        return self._call("dark", n=n, sensor=sensor)
