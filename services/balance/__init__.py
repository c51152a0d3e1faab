"""rainbot balance service: an analytical balance (MT-SICS over serial) weighing what the pipette dispenses."""

from ...shared.registry import ServiceInfo

SERVICE = ServiceInfo("balance", "rainbot.services.balance.service:BalanceService",
                      "run the balance service (an MT-SICS analytical balance over serial)",
                      config="rainbot.services.balance.config:BalanceConfig")
