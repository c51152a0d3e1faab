"""A fleet's cells measure the same formulation differently (their LEDs peak a few nm apart, their pipettes
dispense a percent or two off); each measures one common reference, and its readings are mapped into the
frame of the cell that set the target before the objective sees them.

Why a per-channel scale of absorbance: by Beer-Lambert a reading's absorbance per channel is a sum over
dyes of concentration times an effective extinction coefficient. A pipette that dispenses k % more
scales every concentration, hence every channel's absorbance, by the same factor; an LED a few nm off
changes each channel's effective coefficients, for mixtures near the reference by nearly one factor per
channel. So cell c's correction is g_k = A_ref,frame,k / A_ref,c,k, and a reading T becomes
10^(-g_k * A_k). Channels where the reference barely absorbs carry no scale: there g_k = 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..services.sensor.ryb import absorbance
from ..shared.errors import BadInput

MIN_ABSORBANCE = 0.02  # below this a channel's ratio is noise: it is left uncorrected
GAIN_BOUNDS = (0.5, 2.0)  # a cell this far from the frame is broken, not biased


@dataclass(frozen=True)
class Correction:
    gains: tuple[float, ...]  # per channel, applied to absorbance

    @classmethod
    def identity(cls, channels: int) -> Correction:
        return cls((1.0,) * channels)

    @classmethod
    def between(cls, frame_ref: list[float], cell_ref: list[float], cell: str = "cell") -> Correction:
        """The correction that maps `cell_ref` (this cell's reading of the common reference) onto
        `frame_ref` (the frame cell's); refuses a cell whose reference is too far off to be a bias."""
        if len(frame_ref) != len(cell_ref):
            raise BadInput(f"{cell}: reference has {len(cell_ref)} channels, the frame's {len(frame_ref)}",
                           field="reference")
        a0, ac = absorbance(frame_ref), absorbance(cell_ref)
        usable = (a0 >= MIN_ABSORBANCE) & (ac >= MIN_ABSORBANCE)
        gains = np.where(usable, a0 / np.where(usable, ac, 1.0), 1.0)
        lo, hi = GAIN_BOUNDS
        if ((gains < lo) | (gains > hi)).any():
            worst = float(gains[np.argmax(np.abs(np.log(gains)))])
            raise BadInput(f"{cell}: the common reference absorbs {1 / worst:.2f}x as much there as on the frame "
                           f"cell (a bias is within {1 / hi:g}-{1 / lo:g}x): check its sensor and stocks",
                           field="reference")
        return cls(tuple(round(float(g), 6) for g in gains))

    def apply(self, spectrum: list[float]) -> list[float]:
        if len(spectrum) != len(self.gains):
            raise BadInput(f"a reading of {len(spectrum)} channels for a correction of {len(self.gains)}",
                           field="spectrum")
        g, t = np.asarray(self.gains), np.asarray(spectrum, dtype=float)
        return np.where(g == 1.0, t, 10.0 ** (-g * absorbance(t))).tolist()  # unscaled channels as read
