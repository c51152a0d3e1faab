"""The thermometer's frontend in the lab client (`lab.thermo`)."""

from __future__ import annotations

from typing import Any


class ThermoClient:
    def __init__(self, lab: Any) -> None:
        self.lab = lab

    def read(self) -> float:
        return self.lab.call("thermo", "read")["celsius"]
