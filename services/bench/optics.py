"""Beer-Lambert optics of the mixing vessel and the sensors' channel responses.

c_i = stock_i V_i / V_total; A(l) = path * sum_i c_i A_i(l); T = 10^-A; channel k reads
t_int * gain * K * integral(S(l) T(l) R_k(l) dl) + dark + noise, clipped at full scale.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
from pydantic import Field

from ...shared.model import Model, read_toml, validate

WL = np.arange(380.0, 1001.0, 2.0)  # nm
AS7341_CENTERS = [415, 445, 480, 515, 555, 590, 630, 680]
AS7341_FWHM = [26, 30, 36, 39, 39, 40, 50, 52]


class Band(Model):
    center: float = Field(gt=200, lt=1100)
    fwhm: float = Field(gt=0)
    peak_absorbance: float = Field(1.0, ge=0)
    weight: float = Field(1.0, ge=0)


class DyeSpec(Model):
    bands: list[Band]


class LedSpec(Model):
    bands: list[Band]


class NoiseSpec(Model):
    dark_counts: float = Field(40.0, ge=0)
    read_noise: float = Field(4.0, ge=0)
    shot_factor: float = Field(0.35, ge=0)


class OpticsSpec(Model):
    path_cm: float = Field(1.0, gt=0)
    led: LedSpec
    dyes: dict[str, DyeSpec]
    noise: NoiseSpec = NoiseSpec()


def gauss(center: float, fwhm: float) -> np.ndarray:
    s = fwhm / 2.3548
    return np.exp(-0.5 * ((WL - center) / s) ** 2)


def load_optics(path: str | Path | None = None) -> OpticsSpec:
    p = Path(path) if path else Path(str(resources.files("rainbot.services.bench") / "dyes.toml"))
    return validate(OpticsSpec, read_toml(p), str(p))


@dataclass
class Optics:
    spec: OpticsSpec
    absorb: dict[str, np.ndarray] = field(default_factory=dict)
    led: np.ndarray = field(default_factory=lambda: np.zeros_like(WL))
    strength: dict[str, float] = field(default_factory=dict)  # dye -> this bench's bottle vs its label (1.03)

    def __post_init__(self) -> None:
        for name, d in self.spec.dyes.items():
            self.absorb[name] = sum(b.peak_absorbance * gauss(b.center, b.fwhm) for b in d.bands)
        self.led = sum(b.weight * gauss(b.center, b.fwhm) for b in self.spec.led.bands) + 0.02

    def transmission(self, contents: dict[str, float], dyes: dict[str, tuple[str, float]]) -> np.ndarray:
        """contents: liquid -> uL; dyes: liquid -> (dye name, stock strength)."""
        total = sum(contents.values())
        a = np.zeros_like(WL)
        if total > 0:
            for liq, vol in contents.items():
                dye, stock = dyes.get(liq, ("water", 0.0))
                if dye in self.absorb:
                    a = a + self.absorb[dye] * stock * self.strength.get(dye, 1.0) * vol / total
        return 10.0 ** (-self.spec.path_cm * a)

    def channel_signal(self, transmission: np.ndarray, responses: np.ndarray) -> np.ndarray:
        """integral(S T R_k) per channel, relative to an empty light path (1.0 = blank)."""
        return (responses * (self.led * transmission)).sum(axis=1)


def as7341_responses() -> np.ndarray:
    rows = [gauss(c, w) for c, w in zip(AS7341_CENTERS, AS7341_FWHM, strict=True)]
    rows.append(np.clip((WL - 400) / 300, 0, 1) * (WL < 720))  # clear
    rows.append(gauss(910, 40))  # NIR
    return np.array(rows)


class SimSensor:
    """Counts from a light path: gain, integration time, dark, shot and read noise, full-scale clip."""

    def __init__(self, optics: Optics, responses: np.ndarray, rng: np.random.Generator,
                 ref_counts: float = 30000.0) -> None:
        self.optics = optics
        self.responses = responses
        self.rng = rng
        blank = optics.channel_signal(np.ones_like(WL), responses)
        # K: a blank at the reference settings reads `ref_counts` in every channel.
        self.k = ref_counts / blank

    def expected(self, transmission: np.ndarray | None) -> np.ndarray:
        """Mean signal per channel at the reference settings, without dark (None: the light is off)."""
        if transmission is None:
            return np.zeros(len(self.responses))
        return self.optics.channel_signal(transmission, self.responses) * self.k

    def observe(self, mean_ref: np.ndarray, t_ratio: float, gain_ratio: float, full_scale: float) -> np.ndarray:
        """Counts for signals given at the reference settings: scaled, dark added, shot and read noise, clipped."""
        n = self.optics.spec.noise
        mean = np.asarray(mean_ref, dtype=float) * t_ratio * gain_ratio
        noisy = mean + n.dark_counts * t_ratio + self.rng.normal(0, 1, mean.shape) * np.sqrt(
            n.read_noise**2 + n.shot_factor**2 * np.maximum(mean, 0))
        return np.clip(np.round(noisy), 0, full_scale)

    def counts(self, transmission: np.ndarray | None, t_int_ms: float, gain: float, full_scale: float,
               ref_t_ms: float, ref_gain: float) -> np.ndarray:
        """transmission None: the LED is off (dark)."""
        return self.observe(self.expected(transmission), t_int_ms / ref_t_ms, gain / ref_gain, full_scale)


def tcs34725_responses() -> np.ndarray:
    """R, G, B and clear of the TCS34725 (Gaussian approximations of the datasheet's curves; IR-blocked)."""
    ir_cut = 1.0 / (1.0 + np.exp((WL - 680.0) / 12.0))
    rows = [gauss(615, 70) * ir_cut, gauss(525, 80) * ir_cut, gauss(465, 60) * ir_cut,
            np.clip((WL - 380) / 200, 0, 1) * ir_cut]
    return np.array(rows)
