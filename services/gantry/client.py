"""The gantry's frontend in the lab client."""

from __future__ import annotations

from typing import Any


class GantryClient:
    service = "gantry"

    def __init__(self, lab: Any) -> None:
        self.lab = lab

    def _call(self, verb: str, timeout: float = 180.0, **args: Any) -> dict[str, Any]:
        return self.lab.call(self.service, verb, timeout=timeout, **args)

    def home(self) -> list[float]:
        return self._call("home")["position"]

    def move_to(self, x: float, y: float, z: float, speed: float | None = None, direct: bool = False) -> list[float]:
        args: dict[str, Any] = {"x": x, "y": y, "z": z, "direct": direct}
        if speed is not None:
            args["speed"] = speed
        return self._call("move_to", **args)["position"]

    def to_well(self, labware: str, well: str = "A1", where: str = "above", offset: float = 0.0,
                speed: float | None = None, z: float | None = None) -> list[float]:
        """`z`: an absolute height (mm) instead of where/offset."""
        args: dict[str, Any] = {"labware": labware, "well": well, "where": where, "offset": float(offset)}
        if z is not None:
            args["z"] = float(z)
        if speed is not None:
            args["speed"] = speed
        return self._call("to_well", **args)["position"]

    def position(self) -> dict[str, Any]:
        return self._call("position", timeout=5.0)
