"""Red, yellow and blue percentages: from a reading (measured) and from dispensed volumes (expected).

Measured. Beer-Lambert makes a mixture's absorbance per channel, A_k = -log10(T_k), the sum of each
dye's absorbance at its fraction: A = sum_i f_i a_i, where a_i is the absorbance of dye stock i per
unit volume fraction, taken once from a known dilution (`reference_dye`). Non-negative least squares
over the channels gives the fractions f_i; the percentages are f_i / sum(f) x 100.

Expected. The same percentages from the volumes dispensed: v_i / sum(v) x 100 over the dye stocks
(water dilutes every dye alike and drops out). Measured and expected are then compared in
percentage points, channel counts permitting (an RGB sensor has three channels for three dyes).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from ...shared.errors import BadInput, Refused
from ...shared.vocab import DYES

T_FLOOR = 1e-4  # below this the channel carries no information (absorbance 4)


def absorbance(normalised: list[float] | np.ndarray) -> np.ndarray:
    """A blank-normalised (transmittance-like) spectrum to absorbance per channel."""
    t = np.clip(np.asarray(normalised, dtype=float), T_FLOOR, 1.0)
    return -np.log10(t)


def basis_entry(normalised: list[float], fraction: float) -> list[float]:
    """A dye's absorbance per unit volume fraction, from a reading of its stock at `fraction` in water."""
    if not (math.isfinite(fraction) and 0 < fraction <= 1):
        raise BadInput(f"args.fraction: must be in (0, 1], got {fraction:g}", field="args.fraction")
    return (absorbance(normalised) / fraction).tolist()


def unmix(normalised: list[float], basis: Mapping[str, list[float]]) -> dict[str, float]:
    """Volume fractions of each dye stock that best explain the reading (non-negative least squares)."""
    from scipy.optimize import nnls

    missing = [d for d in DYES if d not in basis]
    if missing:
        raise Refused(f"no reference absorbance for {', '.join(missing)}: run reference_dye for each dye",
                      code="no_dye_reference")
    a = absorbance(normalised)
    m = np.array([basis[d] for d in DYES], dtype=float).T  # channels x dyes
    if m.shape[0] != a.shape[0]:
        raise Refused(f"the dye references have {m.shape[0]} channels, the reading {a.shape[0]}: take them again",
                      code="reference_mismatch")
    f, _ = nnls(m, a)
    return dict(zip(DYES, (float(v) for v in f), strict=True))


def percent(fractions: Mapping[str, float]) -> dict[str, float]:
    total = sum(max(0.0, fractions.get(d, 0.0)) for d in DYES)
    if total <= 0:
        return dict.fromkeys(DYES, 0.0)
    return {d: 100.0 * max(0.0, fractions.get(d, 0.0)) / total for d in DYES}


def measured(normalised: list[float], basis: Mapping[str, list[float]]) -> dict[str, float]:
    return percent(unmix(normalised, basis))


def expected(volumes: Mapping[str, float], dye_of: Mapping[str, str] | None = None) -> dict[str, float]:
    """Percentages from dispensed volumes; `dye_of` maps liquid names to dyes (default: the names are dyes)."""
    by_dye: dict[str, float] = {}
    for liquid, v in volumes.items():
        if not (math.isfinite(v) and v >= 0):
            raise BadInput(f"volumes.{liquid}: must be a finite volume >= 0, got {v}", field=f"volumes.{liquid}")
        dye = (dye_of or {}).get(liquid, liquid)
        by_dye[dye] = by_dye.get(dye, 0.0) + v
    return percent(by_dye)


def error_pp(measured_pct: Mapping[str, float], expected_pct: Mapping[str, float]) -> dict[str, float]:
    """Measured minus expected, percentage points per dye."""
    return {d: measured_pct[d] - expected_pct[d] for d in DYES}
