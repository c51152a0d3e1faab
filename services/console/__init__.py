"""rainbot console: e-stop, run control and approvals from any browser or phone (a small web gateway)."""

from ...shared.registry import ServiceInfo
from ...shared.roles import STOP

# Its own bus credential can stop and pause and ask the gate; every other action is the gate's.
SERVICE = ServiceInfo("console", "rainbot.services.console.gateway:ConsoleService",
                      "the browser console (e-stop, run control, approvals) on one page",
                      config="rainbot.services.console.config:ConsoleConfig", device=False,
                      sends=(*STOP, ("gate", "*")))
