"""The console's [console] section of the bench config: where it listens, the addresses it answers at, TLS.

Operators and their passwords are the gate's ([gate], services/gate): the console never holds them.
"""

from __future__ import annotations

from typing import ClassVar
from urllib.parse import urlsplit

from pydantic import Field, field_validator

from ...shared.config import Section


class ConsoleConfig(Section):
    SECTION: ClassVar[str] = "console"

    bind: str = "127.0.0.1"  # 0.0.0.0 to serve phones on the lab's network (then configure TLS)
    port: int = Field(8080, ge=1, le=65535)
    # The addresses people open the console at (scheme://host[:port]), e.g. "https://bench.lab.example:8443":
    # a request naming any other host, and a page of any other origin, is refused (DNS rebinding, other
    # sites). The console's own address, localhost and any IP address at its port are always accepted.
    public_urls: list[str] = Field(default_factory=list)
    view_login: bool = False  # true: viewing needs a login too (E-STOP is still on the login page)
    tls_cert: str | None = None  # PEM files beside the bench config: with both, the console serves HTTPS
    tls_key: str | None = None
    estop_retry_s: float = Field(2.0, gt=0, le=30)  # re-send the e-stop until every live actuator acked, this long
    max_frame: int = Field(16384, ge=256, le=1 << 20)  # a WebSocket message larger than this is refused

    @field_validator("public_urls")
    @classmethod
    def _urls(cls, v: list[str]) -> list[str]:
        for url in v:
            parts = urlsplit(url)
            if parts.scheme not in ("http", "https") or not parts.hostname or parts.path not in ("", "/") \
                    or parts.query or parts.fragment or parts.username:
                raise ValueError(f"{url!r}: must be scheme://host[:port] (http or https, nothing after)")
        return v
