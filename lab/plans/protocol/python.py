"""Python protocols: a file with `def run(lab)`, for loops and computed volumes over the same steps as a TOML file.

    metadata = {"name": "Dilution series", "vessel": "mix"}

    def run(lab):
        for i, well in enumerate(["plate:A1", "plate:A2", "plate:A3"]):
            lab.transfer("red", well, 200 * (i + 1))
            lab.transfer("water", well, 800 - 200 * i)

The file runs once, before anything moves, with a `lab` that lists the steps it asks for (as Opentrons analyses
a protocol before it runs it): each of its methods is a step kind (steps.py), taking the step's fields in order
or by name and checked as a TOML step is. What it lists is then a protocol like any other: the same dry run,
run log, pause, abort and resume. So a Python protocol cannot read a measurement while it runs (`measure`
returns None): a procedure that decides on results is a campaign, or a script on `rainbot.lab.Lab`.

Its digest covers the file and the steps it listed: a resume continues the run only if the file lists the
same steps again, and refuses (saying so) if it lists others (a protocol that reads the clock, a random
number or another file).
"""

from __future__ import annotations

import hashlib
import json
import runpy
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from ....shared.deck import Deck
from ....shared.errors import BadInput, from_validation
from .protocol import Protocol
from .steps import STEP_TYPES, Step

_BY_KIND: dict[str, type[Step]] = {t.model_fields["kind"].annotation.__args__[0]: t for t in STEP_TYPES}


class StepLister:
    """The `lab` a Python protocol is given: each step kind a method that lists the step, checked."""

    def __init__(self, deck: Deck) -> None:
        self.deck = deck  # a copy of the tracked deck, to read (its wells, what they hold): nothing is booked on it
        self.steps: list[Step] = []

    def __getattr__(self, kind: str) -> Callable[..., None]:
        if kind not in _BY_KIND:
            raise AttributeError(f"lab has no step {kind!r} (steps: {', '.join(_BY_KIND)})")
        model = _BY_KIND[kind]
        fields = [f for f in model.model_fields if f != "kind"]

        def step(*args: Any, **kwargs: Any) -> None:
            if len(args) > len(fields):
                raise BadInput(f"step {len(self.steps) + 1} ({kind}): takes at most {len(fields)} values "
                               f"({', '.join(fields)}), got {len(args)}", field="steps")
            given = dict(zip(fields, args, strict=False))
            twice = set(given) & set(kwargs)
            if twice:
                raise BadInput(f"step {len(self.steps) + 1} ({kind}): {sorted(twice)[0]} given twice", field="steps")
            try:
                self.steps.append(model.model_validate({"kind": kind, **given, **kwargs}))
            except ValidationError as exc:
                raise BadInput(f"step {len(self.steps) + 1} ({kind}): {from_validation(exc).message}",
                               field="steps") from exc

        step.__doc__ = model.__doc__
        return step


def load_python_protocol(path: str | Path, deck: Deck) -> tuple[Protocol, str]:
    """The protocol a Python file's `run(lab)` lists, and its digest (the file and those steps)."""
    p = Path(path)
    if not p.exists():
        raise BadInput(f"{p}: file not found", field="protocol")
    try:
        module = runpy.run_path(str(p), run_name="rainbot_protocol")
    except Exception as exc:
        raise BadInput(f"{p}: {_where(exc, p)}", field="protocol") from exc
    run = module.get("run")
    if not callable(run):
        raise BadInput(f"{p}: defines no run(lab) function (a Python protocol is def run(lab): ...)",
                       field="protocol")
    lister = StepLister(deck.clone())
    try:
        run(lister)
    except BadInput as exc:
        raise BadInput(f"{p}: {exc.message}", field="steps") from exc
    except Exception as exc:
        raise BadInput(f"{p}: run(lab) failed: {_where(exc, p)}", field="protocol") from exc
    meta = module.get("metadata", {})
    if not isinstance(meta, dict):
        raise BadInput(f"{p}: metadata must be a dict (name, description, vessel, ryb_tolerance_pp)",
                       field="metadata")
    if not lister.steps:
        raise BadInput(f"{p}: run(lab) listed no steps", field="steps")
    try:
        proto = Protocol.model_validate({"name": p.stem, **meta, "steps": [s.model_dump() for s in lister.steps]})
    except ValidationError as exc:
        raise BadInput(f"{p}: metadata: {from_validation(exc).message}", field="metadata") from exc
    listed = json.dumps([s.model_dump(mode="json") for s in proto.steps], sort_keys=True).encode()
    return proto, hashlib.sha256(p.read_bytes() + b"\0" + listed).hexdigest()[:16]


def _where(exc: BaseException, path: Path) -> str:
    """The error and the protocol file's line it came from."""
    if isinstance(exc, SyntaxError):
        return f"line {exc.lineno}: {exc.msg}"
    lines = [f for f in traceback.extract_tb(exc.__traceback__) if Path(f.filename).resolve() == path.resolve()]
    at = f"line {lines[-1].lineno}: " if lines else ""
    return f"{at}{type(exc).__name__}: {exc}"
