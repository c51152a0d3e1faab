"""TCP ports on this host: a free one to listen on, and whether an endpoint listens yet."""

from __future__ import annotations

import socket
from collections.abc import Callable


def free_port(host: str = "127.0.0.1") -> int:
    """A port free on `host` now (for a router, a simulator or a server of our own)."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def port_open(endpoint: str) -> Callable[[], bool]:
    """Ready check for a tcp/host:port endpoint."""
    host, _, port = endpoint.split("/", 1)[1].rpartition(":")

    def check() -> bool:
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=0.2):
                return True
        except OSError:
            return False

    return check


def port_taken(endpoint: str) -> bool:
    """Whether a listener could not be opened at a proto/host:port endpoint now (someone else has the port)."""
    host, _, port = endpoint.split("/", 1)[1].rpartition(":")
    host = host.strip("[]")
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a port in TIME_WAIT is free for a router
        try:
            s.bind((host, int(port)))
        except OSError:
            return True
    return port_open(endpoint)()
