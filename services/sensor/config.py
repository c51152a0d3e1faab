"""The sensor's [sensor] section of the bench config: which colour sensors are wired, and how to read them."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, model_validator

from ...shared.config import Section
from ...shared.vocab import SensorName


class SensorConfig(Section):
    """Each sensor is present when its port or I2C bus is set; `measure` picks one by name."""

    SECTION: ClassVar[str] = "sensor"

    as7341_port: str | None = None  # the AS7341 serial bridge
    as7341_i2c_bus: int | None = Field(None, ge=0)  # or the chip directly on /dev/i2c-N
    gy33_port: str | None = None  # GY-33 module over UART
    gy33_integration_ms: float = 100.0
    tcs34725_i2c_bus: int | None = Field(None, ge=0)  # a bare TCS34725 on /dev/i2c-N
    default: SensorName = "as7341"
    normalisation: Literal["blank", "max", "sum", "l2", "clear"] = "blank"
    references: str = "sensor-refs.json"  # blank and dark references, beside the bench config
    readings: int = Field(5, ge=1, le=100)
    timeout_s: float = Field(5.0, gt=0)

    @model_validator(mode="after")
    def _one_as7341(self) -> SensorConfig:
        if self.as7341_port and self.as7341_i2c_bus is not None:
            raise ValueError("as7341_port and as7341_i2c_bus: give one (the bridge or the chip on I2C)")
        return self

    def present(self) -> list[str]:
        return [n for n, on in (("as7341", self.as7341_port or self.as7341_i2c_bus is not None),
                                ("gy33", self.gy33_port), ("tcs34725", self.tcs34725_i2c_bus is not None)) if on]
