"""A Moonraker-compatible HTTP endpoint over the simulated printer (the routes the driver uses)."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlparse

from .klipper_sim import KlipperSim


class MoonrakerSim:
    def __init__(self, sim: KlipperSim, port: int = 0, api_key: str | None = None) -> None:
        self.sim = sim
        self.api_key = api_key
        self._script_lock = threading.Lock()
        self.requests: list[tuple[str, str]] = []  # (method, path), for tests
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *_a: Any) -> None:
                pass

            def _send(self, code: int, body: dict) -> None:
                data = json.dumps(body).encode()
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def _auth(self) -> bool:
                if outer.api_key and self.headers.get("X-Api-Key") != outer.api_key:
                    self._send(401, {"error": {"code": 401, "message": "Unauthorized"}})
                    return False
                return True

            def do_GET(self) -> None:
                outer.requests.append(("GET", self.path))
                if not self._auth():
                    return
                url = urlparse(self.path)
                if url.path == "/printer/info":
                    self._send(200, {"result": {"state": outer.sim.state, "software_version": "sim"}})
                elif url.path == "/printer/objects/query":
                    status = outer.sim.status()
                    q = parse_qs(url.query)
                    out = {}
                    for obj, fields in q.items():
                        wanted = fields[0].split(",") if fields and fields[0] else None
                        src = status.get(obj, {})
                        out[obj] = {k: v for k, v in src.items() if wanted is None or k in wanted}
                    self._send(200, {"result": {"eventtime": outer.sim.clock.now(), "status": out}})
                else:
                    self._send(404, {"error": {"code": 404, "message": "Not Found"}})

            def do_POST(self) -> None:
                outer.requests.append(("POST", self.path))
                if not self._auth():
                    return
                n = int(self.headers.get("Content-Length") or 0)
                try:
                    body = json.loads(self.rfile.read(n) or b"{}")
                except ValueError:
                    self._send(400, {"error": {"code": 400, "message": "malformed JSON"}})
                    return
                path = urlparse(self.path).path
                if path == "/printer/emergency_stop":
                    outer.sim.emergency_stop()
                    self._send(200, {"result": "ok"})
                elif path == "/printer/firmware_restart":
                    outer.sim.execute("FIRMWARE_RESTART")
                    self._send(200, {"result": "ok"})
                elif path == "/printer/gcode/script":
                    script = body.get("script")
                    if not isinstance(script, str):
                        self._send(400, {"error": {"code": 400, "message": "script must be a string"}})
                        return
                    if outer.sim.state != "ready":
                        self._send(503 if outer.sim.state == "startup" else 400,
                                   {"error": {"code": 400, "message": "Shutdown due to M112 command"
                                              if outer.sim.state == "shutdown" else "Klippy not ready"}})
                        return
                    with outer._script_lock:
                        for line in script.split("\n"):
                            resp = outer.sim.execute(line)
                            err = next((r[3:] for r in resp if r.startswith("!! ")), None)
                            if err:  # an error aborts the rest of the script
                                self._send(400, {"error": {"code": 400, "message": err}})
                                return
                    self._send(200, {"result": "ok"})
                else:
                    self._send(404, {"error": {"code": 404, "message": "Not Found"}})

        self.server = ThreadingHTTPServer(("127.0.0.1", port), Handler)
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self._thread = threading.Thread(target=self.server.serve_forever, name="moonraker-sim", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
