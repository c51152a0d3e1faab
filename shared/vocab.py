"""Names several layers share: the sensors a bench may have, the dyes RYB unmixes. One definition each,
so a config, a protocol file, a campaign file and the sensor service accept exactly the same words."""

from __future__ import annotations

from typing import Literal, get_args

SensorName = Literal["as7341", "gy33", "tcs34725"]
DyeName = Literal["red", "yellow", "blue"]
DYES: tuple[str, ...] = get_args(DyeName)
