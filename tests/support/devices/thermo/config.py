"""The thermometer's [thermo] section of the bench config, declared by its package."""

from __future__ import annotations

from pydantic import Field
from rainbot.shared.model import Model


class ThermoConfig(Model):
    offset_c: float = Field(0.0, ge=-5, le=5)  # the probe's calibration offset
