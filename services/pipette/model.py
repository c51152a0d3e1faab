"""Volume by timed actuation: full stroke 30 mm at 15 mm/s = 2.0 s = 1000 uL, with a calibration."""

from __future__ import annotations

import numpy as np

from ...shared.errors import BadInput
from .config import CalibrationPoint, PipetteConfig


def calibration_factor(points: list[CalibrationPoint], volume_ul: float) -> float:
    """The time multiplier at a volume: piecewise linear, flat beyond the ends, 1 without points."""
    pts = sorted(points, key=lambda p: p.nominal_ul)
    if not pts:
        return 1.0
    return float(np.interp(volume_ul, [p.nominal_ul for p in pts], [p.factor for p in pts]))


class PlungerModel:
    def __init__(self, cfg: PipetteConfig, full_ul: float | None = None) -> None:
        self.cfg = cfg
        self.full_ul = full_ul or cfg.max_ul  # volume of a full stroke

    def factor(self, volume_ul: float) -> float:
        return calibration_factor(self.cfg.calibration, volume_ul)

    def check(self, volume_ul: float, field: str = "args.volume_ul") -> None:
        if not self.cfg.min_ul <= volume_ul <= self.cfg.max_ul:
            raise BadInput(f"{field}: {volume_ul:g} uL is outside the pipette's range "
                           f"{self.cfg.min_ul:g}-{self.cfg.max_ul:g} uL", field=field, code="out_of_range")

    def seconds_for(self, volume_ul: float) -> float:
        return volume_ul / self.full_ul * self.cfg.full_stroke_s * self.factor(volume_ul)

    def ul_for_mm(self, plunger_mm: float) -> float:
        """The volume a plunger travel displaces (the inverse of a press)."""
        return plunger_mm / self.cfg.stroke_mm * self.full_ul
