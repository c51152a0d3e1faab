"""Serving the twin: Rerun's own server (its gRPC stream and bundled web viewer) as a child process.

The SDK's in-process server listens on every interface; the `rerun` tool takes a bind address, so
the twin runs it (loopback by default) and streams to it. The child dies with the twin (PDEATHSIG),
and its buffer is bounded by --server-memory-limit: the .rrd on disk keeps everything.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

from ...shared.errors import DeviceError


@dataclass(frozen=True)
class ServeOptions:
    bind: str = "127.0.0.1"
    grpc_port: int = 9876
    web_port: int = 9090
    memory_limit: str = "512MiB"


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


def urls(opts: ServeOptions) -> tuple[str, str]:
    """The web viewer's page (the stream it opens given in the URL; no welcome screen, whose examples would be
    fetched from the internet) and the gRPC stream's URL."""
    host = "127.0.0.1" if opts.bind in ("0.0.0.0", "::") else opts.bind
    grpc = f"rerun+http://{host}:{opts.grpc_port}/proxy"
    return f"http://{host}:{opts.web_port}/?url={quote(grpc, safe='')}&hide_welcome_screen", grpc


class RerunServer:
    def __init__(self, opts: ServeOptions, log_path: Path) -> None:
        self.opts = opts
        host = "127.0.0.1" if opts.bind in ("0.0.0.0", "::") else opts.bind
        self.web_url, self.grpc_url = urls(opts)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = log_path.open("ab")
        cmd = [rerun_tool(), "--serve-web", "--bind", opts.bind, "--port", str(opts.grpc_port),
               "--web-viewer-port", str(opts.web_port), "--server-memory-limit", opts.memory_limit]
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env=dict(os.environ, RERUN_ANALYTICS="0"), preexec_fn=_die_with_parent)
        self._wait_listening(host)

    def _wait_listening(self, host: str, timeout: float = 20.0) -> None:
        import socket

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
