"""Moonraker's HTTP API in front of Klipper (standard library HTTP: no extra dependency on a Pi)."""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from typing import Any

from ...shared.errors import DeviceError, EStopped
from .driver import PrinterDriver


class MoonrakerDriver(PrinterDriver):
    def __init__(self, url: str, api_key: str | None = None) -> None:
        super().__init__()
        self.url = url.rstrip("/")
        self.api_key = api_key

    def _request(self, method: str, path: str, body: dict | None = None, timeout: float = 10.0) -> Any:
        data = json.dumps(body).encode() if body is not None else None
        req = urllib.request.Request(self.url + path, data=data, method=method)
        req.add_header("Content-Type", "application/json")
        if self.api_key:
            req.add_header("X-Api-Key", self.api_key)
        try:
            with urllib.request.urlopen(req, timeout=timeout) as resp:
                return json.loads(resp.read())["result"]
        except urllib.error.HTTPError as exc:
            try:
                msg = json.loads(exc.read())["error"]["message"]
            except Exception:
                msg = exc.reason
            if exc.code == 401:
                raise DeviceError(f"Moonraker refused the API key ({msg})", code="auth") from exc
            if exc.code == 503:
                raise DeviceError(f"Moonraker: Klippy not connected ({msg})") from exc
            if "Shutdown due to M112" in str(msg):
                raise EStopped("printer emergency-stopped") from exc
            raise DeviceError(f"Klipper: {msg}", code="printer") from exc
        except (urllib.error.URLError, OSError, ValueError, KeyError) as exc:
            raise DeviceError(f"Moonraker at {self.url} unreachable or malformed reply: {exc}") from exc

    def open(self) -> None:
        self.printer_state()

    def close(self) -> None:
        pass

    def run(self, lines: list[str], timeout: float) -> list[str]:
        script = "\n".join(lines)
        for line in lines:
            self._log("tx", line)
        res = self._request("POST", "/printer/gcode/script", {"script": script}, timeout=timeout)
        self._log("rx", str(res))
        return []

    def emergency_stop(self) -> None:
        self._log("tx", "emergency_stop")
        self._request("POST", "/printer/emergency_stop", {}, timeout=2.0)

    def printer_state(self) -> str:
        self.state = self._request("GET", "/printer/info", timeout=2.0)["state"]
        return self.state

    def query(self) -> dict[str, Any]:
        return self._request("GET", "/printer/objects/query?toolhead=position,homed_axes", timeout=2.0)[
            "status"]["toolhead"]

    def position(self) -> tuple[float, float, float]:
        x, y, z, _e = self.query()["position"]
        return float(x), float(y), float(z)

    def _restart(self) -> None:
        self._request("POST", "/printer/firmware_restart", {}, timeout=5.0)
