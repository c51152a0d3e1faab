"""The reading model: raw counts, dark subtraction, saturation, normalisation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from ...shared.errors import Refused


@dataclass(frozen=True)
class Reading:
    """One reading of any sensor: raw counts per channel with the settings that produced them."""

    sensor: str  # as7341 | gy33 | tcs34725
    seq: int
    channels: tuple[str, ...]  # the spectral channels first, then clear (and NIR)
    wavelengths: tuple[int, ...]  # nominal centre of each spectral channel, nm
    counts: tuple[int, ...]
    integration_ms: float
    gain: float
    full_scale: int
    # A count at or above this is saturated: full scale, or less where the chip says so (the TCS34725's
    # ripple saturation below 150 ms of integration, ams DN40). None: full scale.
    saturates_at: int | None = None
    flags: tuple[str, ...] = ()  # what the chip itself reported (the AS7341's "analog" or "digital" saturation)

    @property
    def spectral(self) -> tuple[int, ...]:
        return self.counts[: len(self.wavelengths)]

    @property
    def clear(self) -> int | None:
        return self.counts[self.channels.index("clear")] if "clear" in self.channels else None

    @property
    def saturated(self) -> list[str]:
        """Spectral or clear channels at saturation, and the saturation the chip reported (their light is
        unknown: such a reading must never reach an objective as a number)."""
        n = len(self.wavelengths) + (1 if "clear" in self.channels else 0)
        level = self.full_scale if self.saturates_at is None else self.saturates_at
        over = [ch for ch, c in zip(self.channels[:n], self.counts[:n], strict=True) if c >= level]
        return over + [f"{flag} saturation (the chip's status)" for flag in self.flags]

Normalisation = Literal["blank", "max", "sum", "l2", "clear"]


def normalise(counts: np.ndarray, method: Normalisation, dark: np.ndarray | None = None,
              blank: np.ndarray | None = None, clear: float | None = None) -> np.ndarray:
    """Spectral channels (dark-subtracted) to a normalised spectrum.

    blank: divide by the blank (clear water) reference per channel: a transmittance in [0, 1];
    max / sum / l2: divide by that norm of the spectrum; clear: divide by the clear channel.
    """
    c = np.asarray(counts, dtype=float) - (0.0 if dark is None else np.asarray(dark, dtype=float))
    c = np.maximum(c, 0.0)
    if method == "blank":
        if blank is None:
            raise Refused("no blank reference: run 'blank' with clear water first", code="no_blank")
        b = np.asarray(blank, dtype=float) - (0.0 if dark is None else np.asarray(dark, dtype=float))
        return np.clip(c / np.maximum(b, 1e-9), 0.0, 1.0)
    if method == "max":
        return c / max(c.max(), 1e-9)
    if method == "sum":
        return c / max(c.sum(), 1e-9)
    if method == "l2":
        return c / max(float(np.linalg.norm(c)), 1e-9)
    if clear is None:
        raise Refused("clear-channel normalisation needs a clear channel", code="no_clear")
    return c / max(clear, 1e-9)
