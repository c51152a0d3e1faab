"""The console's edge: which addresses it answers at, which pages may talk to it, the headers it sends.

A browser is led to the console by a name. A page of another site that makes its own name resolve to
the console's address (DNS rebinding) sends that name in Host and its own origin in Origin, so every
request's Host must be one the console is opened at, and every WebSocket, login and e-stop POST from a
browser must come from such an origin: the console's own address, `localhost` or any IP address at the
console's port, and the configured `[console] public_urls`. Not the request's own Host header, which
the attacker's page sets.
"""

from __future__ import annotations

import ipaddress
from urllib.parse import urlsplit


def _default_port(scheme: str) -> int:
    return 443 if scheme == "https" else 80


def _host_port(netloc: str, scheme: str) -> tuple[str, int] | None:
    try:
        parts = urlsplit(f"{scheme}://{netloc}")
        return (parts.hostname or "").lower(), parts.port or _default_port(scheme)
    except ValueError:  # a port that is not a number, a bracket left open: not an address we answer at
        return None


def _is_ip_or_localhost(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


class Edge:
    def __init__(self, own_url: str, public_urls: list[str], tls: bool) -> None:
        own = urlsplit(own_url)
        self.scheme = own.scheme
        self.port = own.port or _default_port(own.scheme)
        self.tls = tls
        self.public = {(p.scheme, (p.hostname or "").lower(), p.port or _default_port(p.scheme))
                       for p in map(urlsplit, public_urls)}

    def host_ok(self, host: str | None) -> bool:
        """A request's Host header names an address this console is opened at."""
        hp = _host_port(host or "", self.scheme)
        if hp is None:
            return False
        name, port = hp
        return (_is_ip_or_localhost(name) and port == self.port) or any(
            (name, port) == (h, p) for _s, h, p in self.public)

    def origin_ok(self, origin: str | None) -> bool:
        """A browser's Origin is one of the console's own (never 'null', never another site's)."""
        if not origin:
            return False
        parts = urlsplit(origin)
        if parts.scheme not in ("http", "https") or parts.path not in ("", "/"):
            return False
        hp = _host_port(parts.netloc, parts.scheme)
        if hp is None:
            return False
        name, port = hp
        if (parts.scheme, name, port) in self.public:
            return True
        return parts.scheme == self.scheme and port == self.port and _is_ip_or_localhost(name)

    def headers(self) -> dict[str, str]:
        """What every response carries."""
        # same-origin, not no-referrer: with no-referrer a browser sends a form's Origin as "null"
        out = {"X-Content-Type-Options": "nosniff", "Referrer-Policy": "same-origin"}
        if self.tls:
            out["Strict-Transport-Security"] = "max-age=31536000"
        return out

    @staticmethod
    def page_headers(twin_url: str | None) -> dict[str, str]:
        """The page's own: no framing of it, scripts and connections to itself only, and frames from the
        live twin's origin alone (when the twin has said where it is)."""
        frame = "'none'"
        if twin_url:
            t = urlsplit(twin_url)
            if t.scheme in ("http", "https") and t.hostname:
                frame = f"{t.scheme}://{t.netloc}"
        csp = (f"default-src 'self'; script-src 'self'; connect-src 'self'; frame-src {frame}; img-src 'self' data:; "
               "style-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'; object-src 'none'")
        return {"Cache-Control": "no-store", "X-Frame-Options": "DENY", "Content-Security-Policy": csp}
