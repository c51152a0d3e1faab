"""Serving the twin: Rerun's own server (its gRPC stream and bundled web viewer) as a child process.

The SDK's in-process server listens on every interface; the `rerun` tool takes a bind address, so
the twin runs it (loopback by default) and streams to it. The child dies with the twin (PDEATHSIG),
and its buffer is bounded by --server-memory-limit: the .rrd on disk keeps everything.

Beside it, the twin's layouts as blueprint files (.rbl) over plain HTTP: the viewer's page opens every
`url=` it is given, so a phone's page names the stream and the phone layout (LayoutServer).
"""

from __future__ import annotations

import ctypes
import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import quote

from ...shared.errors import DeviceError

# What the server keeps for a viewer that opens late: it sends all of it first, and a browser without a GPU takes
# it in little faster than it was made, so a big buffer is minutes of history to wade through before the live
# edge (512 MiB: a viewer opened 120 s into a run started 131 s behind; 1 MiB: 38 s; 256 KiB: 10 s, live 5.5 s
# later; benchmarks/twin.py --browser --late 120). 256 KiB is the last few seconds: what changes seldom is
# drawn again every scene.KEYFRAME_S, static shapes are always kept, and the .rrd keeps everything.
SERVER_MEMORY = "256KiB"


@dataclass(frozen=True)
class ServeOptions:
    bind: str = "127.0.0.1"
    grpc_port: int = 9876
    web_port: int = 9090
    memory_limit: str = SERVER_MEMORY
    layout_port: int = 0  # the layouts' HTTP port (0: any free one; the twin's state says which)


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
    """The web viewer's page (the stream it opens given in the URL; no welcome screen, whose examples would be
    fetched from the internet) and the gRPC stream's URL."""
    grpc = f"rerun+http://{_host(opts.bind)}:{opts.grpc_port}/proxy"
    return f"http://{_host(opts.bind)}:{opts.web_port}/?url={quote(grpc, safe='')}&hide_welcome_screen", grpc


class LayoutServer:
    """The layouts (name -> .rbl bytes) at http://host:port/<name>.rbl, readable from any page (the viewer's
    page is another origin); nothing else is served. A thread of the twin's, on its bind address."""

    def __init__(self, bind: str, port: int) -> None:
        self.files: dict[str, bytes] = {}
        files = self.files

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # http.server calls it by this name
                body = files.get(self.path.split("?")[0])
                self.send_response(200 if body is not None else 404)
                self.send_header("Access-Control-Allow-Origin", "*")  # a layout is no secret
                self.send_header("Content-Type", "application/octet-stream")
                self.send_header("Content-Length", str(len(body or b"")))
                self.end_headers()
                self.wfile.write(body or b"")

            def log_message(self, *args: object) -> None:
                pass  # the viewer fetches a layout once a page: nothing worth a line

        server = type("Server", (ThreadingHTTPServer,), {"address_family": socket.AF_INET6 if ":" in bind
                                                         else socket.AF_INET})
        self.httpd = server((bind, port), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self.base = f"http://{_host(bind)}:{self.port}"
        threading.Thread(target=self.httpd.serve_forever, name="twin-layouts", daemon=True).start()

    def put(self, name: str, rbl: bytes) -> str:
        """Serve (or replace) a layout; its URL."""
        self.files[f"/{name}.rbl"] = rbl
        return f"{self.base}/{name}.rbl"

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


class RerunServer:
    def __init__(self, opts: ServeOptions, log_path: Path) -> None:
        self.opts = opts
        host = _host(opts.bind)
        self.web_url, self.grpc_url = urls(opts)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = log_path.open("ab")
        cmd = [rerun_tool(), "--serve-web", "--bind", opts.bind, "--port", str(opts.grpc_port),
               "--web-viewer-port", str(opts.web_port), "--server-memory-limit", opts.memory_limit]
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=dict(os.environ, RERUN_ANALYTICS="0"), preexec_fn=_die_with_parent)
        self._wait_listening(host)

    def _wait_listening(self, host: str, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                self.close()
                raise DeviceError(f"the rerun server exited ({self.proc.returncode}): ports {self.opts.grpc_port}/"
                                  f"{self.opts.web_port} taken? see {self._log.name}", code="serve")
            try:
                with socket.create_connection((host, self.opts.grpc_port), timeout=0.2), \
                        socket.create_connection((host, self.opts.web_port), timeout=0.2):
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
