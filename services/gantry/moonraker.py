"""Moonraker's HTTP API in front of Klipper (standard library HTTP: no extra dependency on a Pi).

Whether the printer is shut down is read from `/printer/info` (state, state_message), never from an
error's text: Moonraker reports multi-line Klipper errors (the shutdown message) as "Unknown", and a
script in flight when the printer stops may even succeed. The emergency stop is handed to a thread of
its own, so the e-stop's acknowledgement never waits on HTTP; it retries until Moonraker confirms, and
how it went is kept in `estop_report` (the gantry's state shows it).
"""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request
from typing import Any

from ...shared.errors import DeviceError, EStopped
from .driver import PrinterDriver, PrinterSetup

ESTOP_RETRY_S = 5.0  # keep asking Moonraker to stop for this long


class MoonrakerDriver(PrinterDriver):
    def __init__(self, url: str, api_key: str | None = None) -> None:
        super().__init__()
        self.url = url.rstrip("/")
        self.api_key = api_key
        self._stopped = threading.Event()
        self._estop_wanted = threading.Event()
        self._closing = threading.Event()
        self._estopper = threading.Thread(target=self._estop_loop, name="moonraker-estop", daemon=True)
        self._estopper.start()

    def _http(self, method: str, path: str, timeout: float) -> tuple[int, Any]:
        """(status, body) of one request; DeviceError when Moonraker cannot be reached or answers nonsense."""
        req = urllib.request.Request(self.url + path, data=b"" if method == "POST" else None, method=method)
        if self.api_key:
            req.add_header("X-Api-Key", self.api_key)
        try:
            try:
                with urllib.request.urlopen(req, timeout=timeout) as resp:
                    return resp.status, json.loads(resp.read())
            except urllib.error.HTTPError as exc:
                return exc.code, json.loads(exc.read() or b"{}")
        except (urllib.error.URLError, OSError, ValueError) as exc:
            raise DeviceError(f"Moonraker at {self.url} unreachable or malformed reply: {exc}", code="link") from exc

    def _request(self, method: str, path: str, timeout: float = 10.0) -> Any:
        code, body = self._http(method, path, timeout)
        if code == 200 and isinstance(body, dict) and "result" in body:
            return body["result"]
        err = body.get("error", {}) if isinstance(body, dict) else {}
        msg = err.get("message", "") if isinstance(err, dict) else ""
        if code == 401:
            raise DeviceError(f"Moonraker refused the API key ({msg or 'Unauthorized'})", code="auth")
        if code == 503:
            self.saw("startup")
            raise DeviceError(f"Moonraker: Klippy not connected ({msg})", code="not_ready")
        if code == 400 and self._shut_down():
            raise EStopped(f"printer is shut down: {self.state_why}")
        raise DeviceError(f"Klipper: {msg or f'HTTP {code}'}", code="printer")

    def _shut_down(self) -> bool:
        """After a refused script: is the printer shut down? (Asked of /printer/info, not read from text.)"""
        try:
            code, body = self._http("GET", "/printer/info", timeout=2.0)
            if code == 200:
                self._note_info(body["result"])
        except (DeviceError, KeyError, TypeError, ValueError, AttributeError):
            return False
        return self.state == "shutdown"

    def _note_info(self, info: Any) -> str:
        if not isinstance(info, dict) or not isinstance(info.get("state"), str):
            raise DeviceError(f"Moonraker's /printer/info is malformed: {str(info)[:80]}")
        if info["state"] not in self.STATES:
            raise DeviceError(f"Moonraker's /printer/info: state {info['state'][:40]!r} is none of "
                              f"{', '.join(self.STATES)}")
        message = info.get("state_message")
        why = message.strip().splitlines()[0] if isinstance(message, str) and message.strip() else ""
        return self.saw(info["state"], why)

    # ----------------------------------------------------------------- the interface
    def open(self) -> None:
        self.printer_state()

    def close(self) -> None:
        self._closing.set()
        self._estop_wanted.set()

    def run(self, lines: list[str], timeout: float) -> list[str]:
        from urllib.parse import quote

        if self._stopped.is_set():
            raise EStopped("printer emergency-stopped")
        for line in lines:
            self._log("tx", line)
        res = self._request("POST", f"/printer/gcode/script?script={quote(chr(10).join(lines))}", timeout=timeout)
        self._log("rx", str(res))
        if self._stopped.is_set():  # a script in flight when the printer stopped can still answer ok
            raise EStopped("printer emergency-stopped")
        return []

    def emergency_stop(self) -> None:
        self._stopped.set()
        self.saw("shutdown", "Shutdown due to webhooks request")
        self.estop_report = {"sent": False, "ms": None, "error": None, "tries": 0}
        self._estop_wanted.set()  # the POST happens on the e-stop thread: this returns at once

    def _estop_loop(self) -> None:
        while True:
            self._estop_wanted.wait()
            self._estop_wanted.clear()
            if self._closing.is_set():
                return
            t0 = time.perf_counter()
            report = self.estop_report if self.estop_report is not None else {}
            while time.perf_counter() - t0 < ESTOP_RETRY_S:
                report["tries"] = report.get("tries", 0) + 1
                self._log("tx", "emergency_stop")
                try:
                    code, _body = self._http("POST", "/printer/emergency_stop", timeout=1.0)
                except DeviceError as exc:
                    report["error"] = str(exc)
                    time.sleep(0.05)
                    continue
                if code == 200:
                    report.update(sent=True, ms=(time.perf_counter() - t0) * 1000, error=None)
                    break
                report["error"] = f"HTTP {code}"
                time.sleep(0.05)
            self.estop_report = report

    def printer_state(self) -> str:
        return self._note_info(self._request("GET", "/printer/info", timeout=2.0))

    def query(self, objects: str) -> dict[str, Any]:
        res = self._request("GET", f"/printer/objects/query?{objects}", timeout=2.0)
        if not isinstance(res, dict) or not isinstance(res.get("status"), dict):
            raise DeviceError(f"Moonraker's objects/query reply is malformed: {str(res)[:80]}")
        return res["status"]

    def position(self) -> tuple[float, float, float]:
        try:
            position = self.query("toolhead=position")["toolhead"]["position"]
        except (KeyError, TypeError) as exc:
            raise DeviceError(f"Moonraker's toolhead.position is missing ({exc})") from exc
        if not isinstance(position, list) or len(position) != 4:
            raise DeviceError(f"Moonraker's toolhead.position: not [x, y, z, e]: {str(position)[:80]}")
        return self.xyz(position[:3], "Moonraker's toolhead.position")

    def setup(self) -> PrinterSetup | None:
        st = self.query("toolhead=axis_minimum,axis_maximum&configfile=settings")
        try:
            return PrinterSetup.from_status(st["toolhead"], st["configfile"]["settings"])
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
            raise DeviceError(f"Moonraker's configfile status is unreadable: {exc}") from exc

    def _restart(self) -> None:
        self._request("POST", "/printer/firmware_restart", timeout=5.0)
        self._stopped.clear()
        self.saw("startup")
