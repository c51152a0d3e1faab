"""rainbot gate: the operators' logins, and the commands the console asks for a logged-in operator."""

from ...shared.registry import ServiceInfo
from ...shared.roles import OPERATOR_VERBS

SERVICE = ServiceInfo("gate", "rainbot.services.gate.service:GateService",
                      "the operators' gate: the console's logins and the commands it asks for them",
                      config="rainbot.services.gate.config:GateConfig", device=False, sends=OPERATOR_VERBS)
