"""What a step learned, written where the services read it: each file copied aside (dated) before it changes,
and replaced whole, so a crash leaves the old file or the new."""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import tomli_w

from ..services.pipette.config import PipetteConfig
from ..shared.config import load_config
from ..shared.jsonlog import file_stamp, write_text_atomic
from .core import Bench, Failed

PACKAGE = Path(__file__).resolve().parents[1]


def _keep(path: Path) -> Path:
    kept = path.with_name(f"{path.name}.{file_stamp()}.bak")
    shutil.copy2(path, kept)
    return kept


def write_pipette(bench: Bench, **fields: object) -> str:
    """Fields of the bench config's [pipette] (the relay map, the plunger's speed), the file kept aside first."""
    cfg = load_config(bench.config_path)  # as the file says now, not as this process found it
    pc = PipetteConfig.of(cfg)
    for name, value in fields.items():
        setattr(pc, name, value)
    kept = _keep(bench.config_path)
    cfg.save(bench.config_path)
    bench.config = cfg
    return f"written to {bench.config_path} [pipette] {', '.join(fields)} (the old file kept as {kept.name})"


def shift_labware(bench: Bench, name: str, dx: float, dy: float) -> str:
    """A labware moved by (dx, dy) mm in the deck file; a deck shipped inside the package is first copied
    beside the bench config, and the config pointed at the copy."""
    cfg = load_config(bench.config_path)
    deck = cfg.path(cfg.deck)
    if PACKAGE in deck.resolve().parents:
        copy = bench.config_path.parent / "deck.toml"
        if copy.exists():
            raise Failed(f"the bench's deck is the shipped {deck.name}, and {copy} already exists: point the "
                         "config's `deck` at your own deck file, then repeat this step")
        shutil.copy2(deck, copy)
        cfg.deck = copy.name
        _keep(bench.config_path)
        cfg.save(bench.config_path)
        deck = copy
    data = tomllib.loads(deck.read_text())
    entry = next((lw for lw in data.get("labware", []) if lw.get("name") == name), None)
    if entry is None:
        raise Failed(f"{deck}: no [[labware]] named {name!r} to move")
    if "at" in entry:
        entry["at"] = [round(entry["at"][0] + dx, 2), round(entry["at"][1] + dy, 2), *entry["at"][2:]]
    else:
        entry["x"], entry["y"] = round(entry["x"] + dx, 2), round(entry["y"] + dy, 2)
    kept = _keep(deck)
    write_text_atomic(deck, tomli_w.dumps(data))
    bench.config = cfg
    return f"written to {deck} (labware {name!r} moved {dx:+.1f}, {dy:+.1f} mm; the old file kept as {kept.name})"
