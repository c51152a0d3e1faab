"""OBS.csv and TARGET.csv: variable columns, `value`, optional spectrum columns s415 ... s680."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from ..shared.errors import BadInput
from .optimiser import WAVELENGTHS, Observation
from .space import Space

SPECTRUM_COLS = [f"s{w}" for w in WAVELENGTHS]


def read_observations(path: str | Path | None, space: Space) -> list[Observation]:
    if path is None or not Path(path).exists() or Path(path).stat().st_size == 0:
        return []
    p = Path(path)
    with p.open(newline="") as fh:
        reader = csv.DictReader(fh)
        header = [h.strip() for h in (reader.fieldnames or [])]
        missing = [c for c in [*space.names, "value"] if c not in header]
        if missing:
            raise BadInput(f"{p}: header lacks column(s) {', '.join(missing)}", field="header")
        has_spec = all(c in header for c in SPECTRUM_COLS)
        out = []
        for i, row in enumerate(reader, start=2):
            row = {k.strip(): (v or "").strip() for k, v in row.items() if k}
            try:
                cand = tuple(int(row[n]) for n in space.names)
            except ValueError as exc:
                raise BadInput(f"{p}: row {i}: variables must be integers ({exc})", field=f"row {i}") from exc
            try:
                value = float(row["value"])
            except ValueError as exc:
                raise BadInput(f"{p}: row {i}: value {row['value']!r} is not a number", field=f"row {i}") from exc
            if not math.isfinite(value):
                raise BadInput(f"{p}: row {i}: value must be finite", field=f"row {i}")
            spec = None
            if has_spec and all(row.get(c) for c in SPECTRUM_COLS):
                try:
                    spec = tuple(float(row[c]) for c in SPECTRUM_COLS)
                except ValueError as exc:
                    raise BadInput(f"{p}: row {i}: spectrum values must be numbers", field=f"row {i}") from exc
            out.append(Observation(cand, value, spec))
    return out


def read_target(path: str | Path) -> list[float]:
    p = Path(path)
    try:
        rows = list(csv.DictReader(p.open(newline="")))
    except FileNotFoundError as exc:
        raise BadInput(f"{p}: file not found", field=str(p)) from exc
    if len(rows) != 1:
        raise BadInput(f"{p}: expected one row of {', '.join(SPECTRUM_COLS)}, got {len(rows)}", field="rows")
    try:
        return [float(rows[0][c]) for c in SPECTRUM_COLS]
    except (KeyError, TypeError, ValueError) as exc:
        raise BadInput(f"{p}: needs numeric columns {', '.join(SPECTRUM_COLS)} ({exc})", field="header") from exc
