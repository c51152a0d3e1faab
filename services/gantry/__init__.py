"""rainbot gantry service: the printer, through Klipper's terminal or Moonraker."""

from ...shared.registry import ServiceInfo

SERVICE = ServiceInfo(
    "gantry", "rainbot.services.gantry.service:GantryService",
    "run the gantry service (Klipper or Moonraker printer)", actuator=True,
    halt="rainbot.services.gantry.halt:halt",
    when_down="gantry not running: the printer may still be moving; use the printer's own stop",
    client="rainbot.services.gantry.client:GantryClient",
    twin="rainbot.services.gantry.twin:draw",
    config="rainbot.services.gantry.config:GantryConfig",
)
