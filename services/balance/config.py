"""The balance's [balance] section of the bench config."""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field

from ...shared.config import Section


class BalanceConfig(Section):
    SECTION: ClassVar[str] = "balance"

    port: str | None = None  # its serial port (a tty, or socket://host:port behind a serial server)
    baudrate: int = Field(9600, gt=0)  # MT-SICS balances ship at 9600 8N1
    timeout_s: float = Field(2.0, gt=0)  # an answer's wait, besides the balance's own wait for stability
    stable_s: float = Field(15.0, gt=0)  # how long `S` may take: the balance waits for a stable reading first
