"""`rainbot-svc doctor`: the guided bring-up of a new bench, step by step, at the bench.

Each step (printer.py, relays.py, pipette.py, sensor.py, camera.py, deck.py registering theirs, as Klipper's
extras register their commands) says what it will move before it moves, may be skipped or repeated, stops on
an E-STOP, and records what it found in the bench's bring-up log (`bring-up.jsonl` beside the bench config,
append-only, each line dated). What it learns goes where the services read it, named: the relay map into the
bench config's [pipette.channels], a labware's true position into the deck file. A bench is ready when every
safety step has passed; the report lists what passed, what was skipped and what is still unverified.
"""

from __future__ import annotations

import importlib

from .core import STEPS, Step

# As a person brings a bench up; the weighing after the deck (it takes tips), the e-stop last (it unhomes).
ORDER = ("printer", "relays", "pipette", "sensor", "camera", "deck", "gravimetric", "estop")


def steps() -> list[Step]:
    """Every step, registered by its module, in the order a person follows them."""
    for module in ORDER:
        importlib.import_module(f"{__name__}.{module}")  # each registers its steps
    return list(STEPS)
