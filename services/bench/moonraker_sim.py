"""Moonraker's HTTP API in front of the simulated klippy, answering as the real Moonraker does.

Codes and bodies follow tests/data/klipper/moonraker-http.txt: `{"result": ...}` on success;
`{"error": {"code", "message", "traceback"}}` otherwise, where a multi-line klippy error (the shutdown
message) arrives as "Unknown" because an HTTP reason phrase cannot hold a newline; 503 "Klippy
Disconnected", then "Klippy Host not connected", while klippy restarts; 401 without the API key;
`toolhead.position` the commanded position and `motion_report.live_position` the live one. Scripts
(in the query string, as Moonraker's own clients send them, or a JSON body) run line by line through
klippy's one command processor; an error ends the script.
"""

from __future__ import annotations

import json
import os
import socket
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlparse

from .klipper_sim import KlipperSim

NO_TRACEBACK = "rainbot simulator: no traceback"


class MoonrakerSim:
    def __init__(self, sim: KlipperSim, port: int = 0, api_key: str | None = None) -> None:
        self.sim = sim
        self.api_key = api_key
        self.requests: list[tuple[str, str]] = []  # (method, path), for tests
        self._told_restart = sim.restarts
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *_a: Any) -> None:
                pass

            def _send(self, code: int, body: dict) -> None:
                data = json.dumps(body, separators=(",", ":")).encode()
                self.send_response(code)
                self.send_header("Content-Type", "application/json; charset=UTF-8")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def _error(self, code: int, message: str) -> None:
                self._send(code, {"error": {"code": code, "message": message, "traceback": NO_TRACEBACK}})

            def _route(self, method: str) -> None:
                outer.requests.append((method, self.path))
                if outer.api_key and self.headers.get("X-Api-Key") != outer.api_key:
                    return self._error(401, "Unauthorized")
                url = urlparse(self.path)
                args = {k: v[-1] for k, v in parse_qs(url.query, keep_blank_values=True).items()}
                if method == "POST":
                    n = int(self.headers.get("Content-Length") or 0)
                    if n:
                        try:
                            body = json.loads(self.rfile.read(n))
                        except ValueError:
                            return self._error(400, "Malformed JSON body")
                        if not isinstance(body, dict):
                            return self._error(400, "Malformed JSON body")
                        args.update({k: v for k, v in body.items() if isinstance(v, str)})
                fn = outer.routes.get((method, url.path))
                if fn is None:
                    return self._error(404, "Not Found")
                code, body = fn(args)
                if code == 200:
                    return self._send(200, {"result": body})
                return self._error(code, body)

            def do_GET(self) -> None:
                self._route("GET")

            def do_POST(self) -> None:
                self._route("POST")

        self.routes = {
            ("GET", "/server/info"): self._server_info,
            ("GET", "/printer/info"): self._printer_info,
            ("GET", "/printer/objects/query"): self._query,
            ("POST", "/printer/gcode/script"): self._script,
            ("POST", "/printer/emergency_stop"): self._estop,
            ("POST", "/printer/firmware_restart"): self._restart,
        }
        self.server = ThreadingHTTPServer(("127.0.0.1", port), Handler)
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self._thread = threading.Thread(target=self.server.serve_forever, name="moonraker-sim", daemon=True)
        self._thread.start()

    # ----------------------------------------------------------------- endpoints: (code, result or message)
    def _disconnected(self) -> tuple[int, str] | None:
        """While klippy restarts: the first request learns of the disconnect, later ones find no host."""
        if self.sim.connected:
            return None
        first = self._told_restart != self.sim.restarts
        self._told_restart = self.sim.restarts
        return 503, "Klippy Disconnected" if first else "Klippy Host not connected"

    def _server_info(self, args: dict) -> tuple[int, Any]:
        s = self.sim
        return 200, {"klippy_connected": s.connected, "klippy_state": s.state if s.connected else "disconnected",
                     "components": ["klippy_connection", "klippy_apis", "webcam"], "failed_components": [],
                     "registered_directories": ["config", "logs", "gcodes"], "warnings": [], "websocket_count": 0,
                     "moonraker_version": "?", "missing_klippy_requirements": [], "api_version": [1, 5, 0],
                     "api_version_string": "1.5.0"}

    def _printer_info(self, args: dict) -> tuple[int, Any]:
        if (err := self._disconnected()) is not None:
            return err
        s = self.sim
        return 200, {"state": s.state, "state_message": s.state_message, "hostname": socket.gethostname(),
                     "klipper_path": "(simulated)", "python_path": "(simulated)", "process_id": os.getpid(),
                     "user_id": os.getuid(), "group_id": os.getgid(), "log_file": "(simulated)",
                     "config_file": self.sim.cfg.files[0] if self.sim.cfg.files else "", "software_version": "?",
                     "cpu_info": "rainbot simulated printer"}

    def _query(self, args: dict) -> tuple[int, Any]:
        if (err := self._disconnected()) is not None:
            return err
        status = self.sim.status()
        out = {}
        for obj, fields in args.items():  # as klippy answers: an unknown object or field is there, empty
            have, wanted = status.get(obj, {}), [f for f in fields.split(",") if f]
            out[obj] = {f: have.get(f) for f in wanted} if wanted else dict(have)
        return 200, {"eventtime": self.sim.clock.now(), "status": out}

    def _script(self, args: dict) -> tuple[int, Any]:
        if (err := self._disconnected()) is not None:
            return err
        script = args.get("script")
        if script is None:
            return 400, "No data for argument: script"
        for line in script.split("\n"):
            res = self.sim.submit(line, broadcast=True).result()
            if res.error is not None:  # an error ends the script; a multi-line one cannot be an HTTP reason
                return 400, res.error if "\n" not in res.error.strip() else "Unknown"
        return 200, "ok"

    def _estop(self, args: dict) -> tuple[int, Any]:
        if (err := self._disconnected()) is not None:
            return err
        self.sim.emergency_stop("webhooks request")
        return 200, "ok"

    def _restart(self, args: dict) -> tuple[int, Any]:
        if (err := self._disconnected()) is not None:
            return err
        self.sim.restart()
        return 200, "ok"

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
