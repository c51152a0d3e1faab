"""A test-only device package (a thermometer): the proof that a new device is one folder. Put on
`rainbot.services`' path, it is found by the CLI, the registry and the lab client with no list edited."""

from rainbot.shared.registry import ServiceInfo

SERVICE = ServiceInfo("thermo", "rainbot.services.thermo.service:ThermoService", "run the thermometer service",
                      client="rainbot.services.thermo.client:ThermoClient",
                      twin="rainbot.services.thermo.twin:draw",
                      config="rainbot.services.thermo.config:ThermoConfig")
