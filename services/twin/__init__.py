"""rainbot twin: the live Rerun twin of the bench, its lossless bus log, replay and export."""

from ...shared.registry import ServiceInfo
from ...shared.roles import STOP

SERVICE = ServiceInfo("twin", "rainbot.services.twin.service:TwinService",
                      "the live twin (a 3D Rerun scene served to any browser) and the bus log", device=False,
                      sends=STOP)
