"""rainbot pipette service: the relay board driving the plunger, the tip ejector, stirrer and pumps."""

from ...shared.registry import ServiceInfo

SERVICE = ServiceInfo(
    "pipette", "rainbot.services.pipette.service:PipetteService",
    "run the pipette service (relay board: plunger, eject, stirrer, pumps)", actuator=True,
    halt="rainbot.services.pipette.halt:halt",
    when_down="pipette not running: relays may still be on; switch the relay board's power off",
    client="rainbot.services.pipette.client:PipetteClient",
    twin="rainbot.services.pipette.twin:draw",
    config="rainbot.services.pipette.config:PipetteConfig",
)
