"""The lab layer (`rainbot.lab`), above the device services: the lab client over the bus and the
procedures that span devices (a transfer, the sensor vessel's pumps) with the deck bookkeeping they
keep in step. `shared/` imports nothing from here or from `services/`; the procedure processes
(runner, CEID campaigns) and the operator's tools use it."""

from .client import EStopResult, Lab, confirmed

__all__ = ["EStopResult", "Lab", "confirmed"]
