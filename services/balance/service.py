"""The balance on the bus: `weigh` (the stable net weight) and `zero`, one at a time."""

from __future__ import annotations

from typing import Any

from ...shared.clock import Clock
from ...shared.config import BenchConfig
from ...shared.errors import DeviceError
from ...shared.service import Context, NoArgs, Service, command
from .config import BalanceConfig
from .sics import SicsBalance


class BalanceService(Service):
    name = "balance"
    actuator = False

    def __init__(self, config: BenchConfig, driver: SicsBalance | None = None, clock: Clock | None = None) -> None:
        super().__init__(config, clock)
        self.cfg = BalanceConfig.of(config)
        if driver is None and not self.cfg.port:
            raise DeviceError("no balance configured: set balance.port in the bench config")
        self.driver = driver or SicsBalance(self.cfg.port or "", self.cfg.baudrate, self.cfg.timeout_s,
                                            self.cfg.stable_s)
        self.last_mg: float | None = None

    def open(self) -> None:
        self.driver.open()

    def close(self) -> None:
        self.driver.close()

    def state_data(self) -> dict[str, Any]:
        return {"serial_number": self.driver.serial_number, "last_mg": self.last_mg}

    @command("weigh")
    def weigh(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """The stable net weight on the pan, in mg (the balance waits for stability first)."""
        self.last_mg = round(self.driver.weigh_mg(), 3)
        return {"mass_mg": self.last_mg}

    @command("zero")
    def zero(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """Zero the balance (what is on the pan weighs 0 from now)."""
        self.driver.zero()
        return {"zeroed": True}
