"""Labware as Opentrons defines it: a load name from the Labware Library (`corning_96_wellplate_360ul_flat`) or a
Labware Creator file (schema 2), checked against the library's own JSON schema, and placed on the deck.

A definition's frame has its origin at the labware's front-left-bottom corner, +Y towards the back; a well's
x, y is the centre of its opening and z the height of its inner bottom. Placed at `at` (printer mm) and turned
by a multiple of 90 degrees about that corner, every well lands in printer coordinates. What a definition
cannot know about this bench (how far the cone presses into a tip to seat it) is the deck file's.
"""

from __future__ import annotations

import difflib
import json
import logging
import math
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from .errors import BadInput


@dataclass(frozen=True)
class WellShape:
    """One well in its labware's frame (mm, uL)."""

    x: float
    y: float
    z: float  # the inner bottom above the labware's bottom
    depth: float
    diameter: float | None  # a round opening, else `size`
    size: tuple[float, float] | None
    capacity_ul: float


@dataclass(frozen=True)
class Definition:
    """What the placement needs of a definition; `raw` is the definition itself, as checked."""

    origin: str  # "corning_96_wellplate_360ul_flat/2" (library) or the file's path
    display_name: str
    dimensions: tuple[float, float, float]  # x, y, z of the labware's outline
    wells: dict[str, WellShape]  # in the definition's order (by columns: the order tips are taken)
    tiprack: bool
    tip_length_mm: float | None
    raw: dict[str, Any]


def _library() -> Any:
    # It logs where its data lives at INFO on first use: a line in every service's and the demo's output.
    logging.getLogger("opentrons_shared_data").setLevel(logging.WARNING)
    try:
        from opentrons_shared_data import labware
    except ImportError as exc:  # a base dependency; a broken install says so instead of a traceback
        raise BadInput("labware definitions need opentrons-shared-data (pip install rainbot)",
                       field="load") from exc
    return labware


@cache
def _validator() -> Any:
    import jsonschema

    schema = _library().load_schema()
    return jsonschema.validators.validator_for(schema)(schema)


@cache
def library_versions() -> dict[str, list[int]]:
    """Every load name the installed Labware Library holds (schema 2), with its versions."""
    out: dict[str, list[int]] = {}
    for name, version, schema in _library().list_definitions():
        if schema == 2:
            out.setdefault(name, []).append(version)
    return {k: sorted(v) for k, v in out.items()}


@cache
def library_definition(load: str, version: int | None = None) -> Definition:
    """A definition from the Labware Library; `version` None: its newest. The library is what the schema
    describes (Opentrons checks every definition it ships against it), so only a file is checked here."""
    versions = library_versions().get(load)
    if versions is None:
        near = difflib.get_close_matches(load, library_versions(), n=3, cutoff=0.6)
        hint = f" (did you mean {', '.join(near)}?)" if near else " (see labware.opentrons.com for load names)"
        raise BadInput(f"load: {load!r} is not in the Opentrons Labware Library{hint}", field="load")
    if version is None:
        version = versions[-1]
    elif version not in versions:
        raise BadInput(f"version: {load} has versions {', '.join(map(str, versions))}, not {version}",
                       field="version")
    return parse_definition(_library().load_definition(load, version), f"{load}/{version}", checked=True)


def file_definition(path: Path) -> Definition:
    """A Labware Creator file (JSON, schema 2)."""
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise BadInput(f"definition: no such file {path}", field="definition") from exc
    except ValueError as exc:
        raise BadInput(f"definition: {path} is not JSON ({exc})", field="definition") from exc
    return parse_definition(raw, str(path))


def parse_definition(raw: Any, origin: str, checked: bool = False) -> Definition:
    """A definition checked against Opentrons' labware schema 2 (unless `checked` already), then its wells read."""
    if not isinstance(raw, dict) or raw.get("schemaVersion") != 2:
        got = raw.get("schemaVersion") if isinstance(raw, dict) else type(raw).__name__
        raise BadInput(f"definition: {origin}: expected an Opentrons labware definition with schemaVersion 2, "
                       f"got {got!r}", field="definition")
    if not checked:
        _check(raw, origin)
    wells: dict[str, WellShape] = {}
    for name in (w for column in raw["ordering"] for w in column):
        if name not in raw["wells"]:
            raise BadInput(f"definition: {origin}: ordering names well {name!r}, which wells does not define",
                           field="definition")
        w = raw["wells"][name]
        round_ = w["shape"] == "circular"
        diameter = float(w["diameter"]) if round_ else None
        size = None if round_ else (float(w["xDimension"]), float(w["yDimension"]))
        if (diameter or 0) <= 0 and (size is None or min(size) <= 0):
            raise BadInput(f"definition: {origin}: wells.{name}: its opening must have a positive size",
                           field="definition")
        if w["depth"] <= 0 or w["totalLiquidVolume"] <= 0:
            raise BadInput(f"definition: {origin}: wells.{name}: depth and totalLiquidVolume must be > 0",
                           field="definition")
        wells[name] = WellShape(float(w["x"]), float(w["y"]), float(w["z"]), float(w["depth"]), diameter, size,
                                float(w["totalLiquidVolume"]))
    p, d = raw["parameters"], raw["dimensions"]
    tiprack = bool(p["isTiprack"])
    if tiprack and not p.get("tipLength"):
        raise BadInput(f"definition: {origin}: a tip rack must give parameters.tipLength", field="definition")
    return Definition(origin, raw["metadata"]["displayName"],
                      (float(d["xDimension"]), float(d["yDimension"]), float(d["zDimension"])), wells, tiprack,
                      float(p["tipLength"]) if tiprack else None, raw)


def _check(raw: dict[str, Any], origin: str) -> None:
    import jsonschema

    error = jsonschema.exceptions.best_match(_validator().iter_errors(raw))
    while error is not None and error.context:  # "not valid under any of the given schemas": say which rule,
        branches: dict[Any, list[Any]] = {}     # of the branch it came nearest to (a round well's, a square's)
        for sub in error.context:
            branches.setdefault(sub.relative_schema_path[0], []).append(sub)
        error = jsonschema.exceptions.best_match(min(branches.values(), key=len))
    if error is not None:
        where = ".".join(str(p) for p in error.absolute_path) or "(top level)"
        raise BadInput(f"definition: {origin}: {where}: {error.message}", field="definition")


def turn(dx: float, dy: float, degrees: int) -> tuple[float, float]:
    """(dx, dy) turned counter-clockwise (seen from above) by a multiple of 90 degrees."""
    c, s = round(math.cos(math.radians(degrees))), round(math.sin(math.radians(degrees)))
    return dx * c - dy * s, dx * s + dy * c
