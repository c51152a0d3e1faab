"""Serving the twin: Rerun's own gRPC server as a child process, and the twin's viewer page.

The SDK's in-process server listens on every interface; the `rerun` tool takes a bind address, so
the twin runs it (loopback by default) and streams to it. The child dies with the twin (PDEATHSIG),
and its buffer is bounded by --server-memory-limit: the .rrd on disk keeps everything.

The page a person opens is the twin's own (ViewerPage, on the web port): Rerun's viewer code with the
twin's options (the viewer's memory bounded, nothing fetched from the internet, phones welcome), the
stream, and the layouts as blueprint files (.rbl): `?layout=phone` opens the stream with the phone's.
"""

from __future__ import annotations

import ctypes
import gzip
import json
import os
import shutil
import signal
import socket
import subprocess
import threading
import time
import urllib.request
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from ...shared.errors import DeviceError
from ...shared.ports import free_port

# What the server keeps for a viewer that opens late: it sends all of it first, and a browser without a GPU takes
# it in little faster than it was made, so a big buffer is minutes of history to wade through before the live
# edge (512 MiB: a viewer opened 120 s into a run started 131 s behind; 1 MiB: 38 s; 256 KiB: 10 s, live 5.5 s
# later; benchmarks/twin.py --browser --late 120). 256 KiB is the last few seconds: what changes seldom is
# drawn again every scene.KEYFRAME_S, static shapes are always kept, and the .rrd keeps everything.
SERVER_MEMORY = "256KiB"
# What the viewer in the browser keeps before it drops the oldest data (Rerun's own default is 75 % of the
# machine's RAM, which a phone's tab does not have): the tab stays under 1 GB over hours.
VIEWER_MEMORY = "400MB"


@dataclass(frozen=True)
class ServeOptions:
    bind: str = "127.0.0.1"
    grpc_port: int = 9876
    web_port: int = 9090
    memory_limit: str = SERVER_MEMORY
    viewer_memory: str = VIEWER_MEMORY


def rerun_tool() -> str:
    """The rerun binary itself: the `rerun` on PATH is a Python wrapper that runs it as its own child, so
    stopping (or outliving) the wrapper would leave the server running."""
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).with_name("rerun")
        if binary.exists():
            return str(binary)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if not found:
        raise DeviceError("the twin needs the rerun tool (pip install 'rainbot[twin]')")
    return found


def _die_with_parent() -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: a SIGKILLed twin leaves no server behind


def _host(bind: str) -> str:
    return "127.0.0.1" if bind in ("0.0.0.0", "::") else bind


def urls(opts: ServeOptions) -> tuple[str, str]:
    """The twin's viewer page (it opens the stream itself) and the gRPC stream's URL."""
    return f"http://{_host(opts.bind)}:{opts.web_port}/", f"rerun+http://{_host(opts.bind)}:{opts.grpc_port}/proxy"


class ViewerPage:
    """The twin's web page at http://bind:web_port/: the viewer page (static/viewer.html), Rerun's viewer code
    under /viewer-<version>/ (fetched once from the rerun server's own web port and kept gzipped: 43 MB of
    Wasm is 13 MB over a phone's Wi-Fi, and a versioned path can be cached for good), and the layouts
    (/<name>.rbl). Nothing else is served. A thread of the twin's."""

    def __init__(self, opts: ServeOptions, assets_url: str) -> None:
        import rerun

        self.files: dict[str, tuple[str, bytes]] = {}  # path -> (content type, gzipped body)
        self.assets = f"/viewer-{rerun.__version__}"
        self._origin = assets_url
        self._fetched = threading.Event()
        self.error: str | None = None
        page = (Path(__file__).with_name("static") / "viewer.html").read_text()
        twin = {"grpc_port": opts.grpc_port, "memory_limit": opts.viewer_memory, "assets": self.assets,
                "layouts": []}
        self._page = (page, twin)
        # The viewer reports its use to Rerun's servers, with no switch for it in this version: the page may
        # connect to itself and to the stream's port alone, so the browser refuses anything else.
        self.csp = ("default-src 'self'; script-src 'self' 'unsafe-inline' 'wasm-unsafe-eval'; "
                    f"connect-src 'self' http://*:{opts.grpc_port} https://*:{opts.grpc_port}; "
                    "img-src 'self' data: blob:; style-src 'self' 'unsafe-inline'; worker-src 'self' blob:; "
                    "object-src 'none'; base-uri 'none'")
        files, fetched, this = self.files, self._fetched, self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # http.server calls it by this name
                path = self.path.split("?")[0]
                if path == "/":
                    return self._send("text/html; charset=utf-8", this.page(), "no-store", csp=this.csp)
                if path.startswith(this.assets):
                    fetched.wait(60)
                got = files.get(path)
                if got is None:
                    said = this.error if path.startswith(this.assets) and this.error else "not found"
                    return self._send("text/plain", said.encode(), "no-store", 503 if said != "not found" else 404)
                cache = "public, max-age=31536000, immutable" if path.startswith(this.assets) else "no-store"
                self._send(got[0], got[1], cache, gzipped=True)

            def _send(self, kind: str, body: bytes, cache: str, status: int = 200, gzipped: bool = False,
                      csp: str | None = None) -> None:
                if gzipped and "gzip" not in self.headers.get("Accept-Encoding", ""):
                    body, gzipped = gzip.decompress(body), False
                self.send_response(status)
                self.send_header("Content-Type", kind)
                self.send_header("Cache-Control", cache)
                self.send_header("Access-Control-Allow-Origin", "*")  # nothing here is secret
                if gzipped:
                    self.send_header("Content-Encoding", "gzip")
                if csp:
                    self.send_header("Content-Security-Policy", csp)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args: object) -> None:
                pass  # a page and three files a viewer: nothing worth a line

        server = type("Server", (ThreadingHTTPServer,), {"address_family": socket.AF_INET6 if ":" in opts.bind
                                                         else socket.AF_INET})
        self.httpd = server((opts.bind, opts.web_port), Handler)
        self.httpd.daemon_threads = True
        self.base = f"http://{_host(opts.bind)}:{self.httpd.server_address[1]}"
        self.url = f"{self.base}/"
        threading.Thread(target=self.httpd.serve_forever, name="twin-page", daemon=True).start()
        threading.Thread(target=self._fetch, name="twin-viewer-code", daemon=True).start()

    def _fetch(self) -> None:
        """Rerun's viewer code from its own server, gzipped once (a few seconds on a Pi, off the twin's path)."""
        try:
            for name, kind in (("re_viewer.js", "text/javascript"), ("re_viewer_bg.wasm", "application/wasm")):
                with urllib.request.urlopen(f"{self._origin}/{name}", timeout=30) as r:
                    self.files[f"{self.assets}/{name}"] = (kind, gzip.compress(r.read(), compresslevel=6))
        except OSError as e:
            self.error = f"the viewer's code could not be fetched from the rerun server: {e}"
        finally:
            self._fetched.set()

    def page(self) -> bytes:
        html, twin = self._page
        twin = {**twin, "layouts": sorted(p[1:-4] for p in self.files if p.endswith(".rbl"))}
        # "<" escaped: the JSON sits in a <script> element and must not close it
        return html.replace("__TWIN__", json.dumps(twin).replace("<", "\\u003c")).replace(
            "__ASSETS__", self.assets).encode()

    def put(self, name: str, rbl: bytes) -> str:
        """Serve (or replace) a layout; the page that opens the stream with it."""
        self.files[f"/{name}.rbl"] = ("application/octet-stream", gzip.compress(rbl))
        return f"{self.base}/?layout={name}"

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


class RerunServer:
    """The gRPC stream, and Rerun's bundled web viewer on a port of its own (the twin's page takes its code from
    there: the viewer's code is built into the rerun tool)."""

    def __init__(self, opts: ServeOptions, log_path: Path) -> None:
        self.opts = opts
        host = _host(opts.bind)
        self.grpc_url = urls(opts)[1]
        self.assets_port = free_port(host)
        self.assets_url = f"http://{host}:{self.assets_port}"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = log_path.open("ab")
        # the page is the twin's, on another port: the stream lets it in, on whatever name the host was reached
        cors = [arg for scheme in ("http", "https") for arg in ("--cors-allow-origin", f"{scheme}://*:{opts.web_port}")]
        cmd = [rerun_tool(), "--serve-web", "--bind", opts.bind, "--port", str(opts.grpc_port),
               "--web-viewer-port", str(self.assets_port), "--server-memory-limit", opts.memory_limit, *cors]
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=dict(os.environ, RERUN_ANALYTICS="0"), preexec_fn=_die_with_parent)
        self._wait_listening(host)

    def _wait_listening(self, host: str, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                self.close()
                raise DeviceError(f"the rerun server exited ({self.proc.returncode}): port {self.opts.grpc_port} "
                                  f"taken? see {self._log.name}", code="serve")
            try:
                with socket.create_connection((host, self.opts.grpc_port), timeout=0.2), \
                        socket.create_connection((host, self.assets_port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.1)
        self.close()
        raise DeviceError(f"the rerun server did not listen on {host}:{self.opts.grpc_port} within {timeout:g} s",
                          code="serve")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        self._log.close()
