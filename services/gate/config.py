"""The gate's [gate] section: the operators (scrypt hashes), how long a login lasts, the login throttle.

On a secured bench this section belongs in the gate's own role file (`as-gate.toml`, 0600), never in the
bench config every host reads: the hashes are only for the gate's eyes.
"""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field, field_validator

from ...shared.config import Section
from ...shared.keys import NAME_PATTERN
from .passwords import is_hash


class GateConfig(Section):
    SECTION: ClassVar[str] = "gate"

    # Operators (reset, resume, approve, move from the console) by name: a salted scrypt hash from
    # `rainbot-svc gate-password`.
    operators: dict[str, str] = Field(default_factory=dict)
    session_s: float = Field(8 * 3600.0, gt=0, le=7 * 86400)  # a login lasts this long at most
    idle_s: float = Field(1800.0, gt=0, le=86400)  # ... and ends after this long unused
    free_tries: int = Field(3, ge=1, le=20)  # failed logins per name (and per source) before the waits begin
    first_wait_s: float = Field(2.0, gt=0, le=600)  # then 2x, 4x ... (throttle.py)
    max_wait_s: float = Field(300.0, gt=0, le=86400)

    @field_validator("operators")
    @classmethod
    def _hashes(cls, v: dict[str, str]) -> dict[str, str]:
        import re

        for name, h in v.items():
            if not re.match(NAME_PATTERN, name):
                raise ValueError(f"{name!r}: an operator's name must match {NAME_PATTERN}")
            if not is_hash(h):
                raise ValueError(f"{name}: not a hash from `rainbot-svc gate-password` (never a plain password)")
        return v
