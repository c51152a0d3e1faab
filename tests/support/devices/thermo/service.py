"""The thermometer's service: one verb, its reading."""

from __future__ import annotations

from typing import Any

from rainbot.shared.service import Context, NoArgs, Service, command


class ThermoService(Service):
    name = "thermo"
    actuator = False

    @command("read", NoArgs, motion=False)
    def read(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """The vessel's temperature, C."""
        return {"celsius": 21.5 + self.config.section("thermo").offset_c}
