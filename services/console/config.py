"""The console's [console] section of the bench config: where it listens, who may operate, TLS."""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field, field_validator

from ...shared.config import Section


class ConsoleConfig(Section):
    SECTION: ClassVar[str] = "console"

    bind: str = "127.0.0.1"  # 0.0.0.0 to serve phones on the lab's network (then configure TLS)
    port: int = Field(8080, ge=1, le=65535)
    # Operators (reset, resume, approve, move) by name: a salted scrypt hash from `rainbot-svc console
    # console-password`. Anyone who can open the page sees everything and may press E-STOP.
    operators: dict[str, str] = Field(default_factory=dict)
    view_login: bool = False  # true: viewing needs a login too (E-STOP is still on the login page)
    tls_cert: str | None = None  # PEM files beside the bench config: with both, the console serves HTTPS
    tls_key: str | None = None
    estop_retry_s: float = Field(2.0, gt=0, le=30)  # re-send the e-stop until every live actuator acked, this long
    max_frame: int = Field(16384, ge=256, le=1 << 20)  # a WebSocket message larger than this is refused

    @field_validator("operators")
    @classmethod
    def _hashes(cls, v: dict[str, str]) -> dict[str, str]:
        for name, h in v.items():
            if not h.startswith("scrypt$") or h.count("$") != 5:
                raise ValueError(f"{name}: not a hash from `rainbot-svc console-password` (never a plain "
                                 "password)")
        return v
