"""The pipette's frontend in the lab client."""

from __future__ import annotations

from typing import Any


class PipetteClient:
    service = "pipette"

    def __init__(self, lab: Any) -> None:
        self.lab = lab

    def _call(self, verb: str, timeout: float = 60.0, **args: Any) -> dict[str, Any]:
        return self.lab.call(self.service, verb, timeout=timeout, **args)

    def pick_tip(self, tip: str = "") -> dict[str, Any]:
        return self._call("pick_tip", tip=tip)

    def press(self, volume_ul: float) -> dict[str, Any]:
        return self._call("press", volume_ul=float(volume_ul))

    def release(self, source: str = "") -> dict[str, Any]:
        return self._call("release", source=source)

    def dispense(self, volume_ul: float | None = None) -> dict[str, Any]:
        return self._call("dispense", **({} if volume_ul is None else {"volume_ul": float(volume_ul)}))

    def eject(self, force: bool = False) -> dict[str, Any]:
        return self._call("eject", force=force)

    def switch(self, role: str, mode: str = "on", seconds: float = 0.0) -> dict[str, Any]:
        return self._call("switch", role=role, mode=mode, seconds=float(seconds), timeout=max(60.0, seconds * 2 + 30))

    def stir(self, mode: str = "on", seconds: float = 0.0) -> dict[str, Any]:
        return self.switch("stirrer", mode, seconds)

    def jog(self, channel: int, seconds: float = 0.3) -> dict[str, Any]:
        """One board channel on for `seconds`, by its number (bring-up)."""
        return self._call("jog", channel=channel, seconds=float(seconds))
