"""Gravimetric calibration: weighed dispenses -> accuracy and precision per nominal volume -> a time correction.

Readings are a CSV with the header `volume_ul,mass_mg`, one row per weighed dispense. Per nominal volume:
mean mass, sample SD (n-1), CV %, mean volume (mass / water density), error against nominal. The fitted
correction is the actuation-time multiplier that would have delivered the nominal volume (volume is
proportional to on-time), composed with any calibration already in effect when the readings were taken.
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from dataclasses import astuple, dataclass, fields
from pathlib import Path

from ...shared.errors import BadInput
from .config import CalibrationPoint
from .model import calibration_factor

DEFAULT_DENSITY = 0.998  # mg/uL, water near 21 C
HEADER = ("volume_ul", "mass_mg")


def water_density(temp_c: float) -> float:
    """Air-free water density in mg/uL (Tanaka et al. 2001, Metrologia 38:301), valid 0-40 C."""
    if not (math.isfinite(temp_c) and 0.0 <= temp_c <= 40.0):
        raise BadInput(f"temperature: {temp_c:g} C is outside 0-40 C (the density formula's range)",
                       field="temperature")
    a1, a2, a3, a4, a5 = -3.983035, 301.797, 522528.9, 69.34881, 999.974950
    t = temp_c
    kg_m3 = a5 * (1 - (t + a1) ** 2 * (t + a2) / (a3 * (t + a4)))
    return kg_m3 / 1000.0


@dataclass(frozen=True)
class VolumeStats:
    nominal_ul: float
    n: int
    mean_mg: float
    sd_mg: float
    cv_pct: float
    mean_ul: float
    error_ul: float
    error_pct: float
    factor: float  # time multiplier that would have delivered the nominal volume


def read_readings(path: str | Path) -> list[tuple[float, float]]:
    """Validated (volume_ul, mass_mg) rows; errors name the line and the field."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise BadInput(f"{p}: cannot read the readings file: {exc.strerror}", field="readings") from exc
    rows = list(csv.reader(text.splitlines()))
    if not rows or [c.strip() for c in rows[0]] != list(HEADER):
        got = ",".join(rows[0]) if rows else "(empty file)"
        raise BadInput(f"{p}: line 1: the header must be exactly 'volume_ul,mass_mg', got {got!r}", field="header")
    out: list[tuple[float, float]] = []
    for line, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 2:
            raise BadInput(f"{p}: line {line}: expected 2 fields (volume_ul,mass_mg), got {len(row)}", field="row")
        vals = []
        for name, cell in zip(HEADER, row, strict=True):
            try:
                v = float(cell)
            except ValueError:
                raise BadInput(f"{p}: line {line}: {name}: {cell.strip()!r} is not a number", field=name) from None
            if not math.isfinite(v) or v <= 0:
                raise BadInput(f"{p}: line {line}: {name}: must be a finite number > 0, got {cell.strip()}",
                               field=name)
            vals.append(v)
        out.append((vals[0], vals[1]))
    if not out:
        raise BadInput(f"{p}: no readings below the header", field="readings")
    return out


def summarise(readings: list[tuple[float, float]], density: float = DEFAULT_DENSITY,
              calibration: list[CalibrationPoint] | None = None) -> list[VolumeStats]:
    """Statistics per nominal volume; every volume needs >= 2 replicates for a sample SD."""
    if not (math.isfinite(density) and 0.9 <= density <= 1.1):
        raise BadInput(f"density: {density:g} mg/uL is not a plausible aqueous density (0.9-1.1)", field="density")
    groups: dict[float, list[float]] = defaultdict(list)
    for vol, mass in readings:
        groups[vol].append(mass)
    few = [f"{v:g} uL ({len(ms)})" for v, ms in sorted(groups.items()) if len(ms) < 2]
    if few:
        raise BadInput(f"readings: fewer than 2 replicates for {', '.join(few)}: a sample SD needs 2 or more",
                       field="volume_ul")
    stats = []
    for nominal, masses in sorted(groups.items()):
        n = len(masses)
        mean = sum(masses) / n
        sd = math.sqrt(sum((x - mean) ** 2 for x in masses) / (n - 1))
        mean_ul = mean / density
        prior = calibration_factor(calibration or [], nominal)
        stats.append(VolumeStats(nominal, n, mean, sd, 100 * sd / mean, mean_ul, mean_ul - nominal,
                                 100 * (mean_ul - nominal) / nominal, prior * nominal / mean_ul))
    return stats


def fit_calibration(stats: list[VolumeStats]) -> list[CalibrationPoint]:
    """One point per nominal volume; a correction beyond +-50 % means the run is wrong, not the pipette."""
    out = []
    for s in stats:
        if not 0.5 < s.factor < 1.5:
            raise BadInput(f"volume {s.nominal_ul:g} uL: the fitted time factor {s.factor:.3f} is outside 0.5-1.5; "
                           "check the density, the units (mg) and the balance", field="factor")
        out.append(CalibrationPoint(nominal_ul=s.nominal_ul, factor=round(s.factor, 5)))
    return out


def table(stats: list[VolumeStats]) -> str:
    head = f"{'nominal uL':>10} {'n':>3} {'mean mg':>10} {'SD mg':>8} {'CV %':>6} {'mean uL':>9} " \
           f"{'error uL':>9} {'error %':>8} {'factor':>8}"
    lines = [head]
    for s in stats:
        lines.append(f"{s.nominal_ul:>10g} {s.n:>3d} {s.mean_mg:>10.2f} {s.sd_mg:>8.3f} {s.cv_pct:>6.3f} "
                     f"{s.mean_ul:>9.2f} {s.error_ul:>+9.2f} {s.error_pct:>+8.3f} {s.factor:>8.5f}")
    return "\n".join(lines)


def write_stats(stats: list[VolumeStats], path: str | Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([fl.name for fl in fields(VolumeStats)])
        for s in stats:
            w.writerow([f"{v:.6g}" if isinstance(v, float) else v for v in astuple(s)])


def write_readings(readings: list[tuple[float, float]], path: str | Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        w.writerows([(f"{v:g}", f"{m:.2f}") for v, m in readings])
