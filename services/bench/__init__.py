"""rainbot bench: the simulated hardware (one world, each device on its real wire protocol)."""

from ...shared.registry import ServiceInfo

SERVICE = ServiceInfo("bench", "rainbot.services.bench.service:BenchService",
                      "run the simulated bench (printer, relay board, sensors)",
                      config="rainbot.services.bench.config:SimConfig",
                      watches=("run/event",))  # the deck's changes, which the simulated person makes at the bench
