"""Protocol files: a TOML list of steps, validated as a whole (every problem listed) before anything moves.

    name = "RYB proof of concept"
    [[steps]]
    kind = "transfer"
    source = "red"
    destination = "mix"
    volume_ul = 300
"""

from __future__ import annotations

import functools
import hashlib
import operator
from pathlib import Path
from typing import Annotated

from pydantic import Field, ValidationError

from ....shared.errors import BadInput
from ....shared.model import Model, read_toml
from .steps import KINDS, STEP_TYPES

# The step kinds and what each does: steps.py. A protocol's steps are any of them, told apart by `kind`.
AnyStep = Annotated[functools.reduce(operator.or_, STEP_TYPES), Field(discriminator="kind")]


class Protocol(Model):
    name: str = Field(min_length=1)
    description: str = ""
    vessel: str = "mix"  # the stirred, sensed vessel that empty/fill/mix/measure act on
    ryb_tolerance_pp: float = Field(2.0, gt=0)  # the RYB check passes when the mean absolute error is within this
    steps: list[AnyStep] = Field(min_length=1)


def load_protocol(path: str | Path) -> tuple[Protocol, str]:
    """The validated protocol and its digest (a resumed run must be the same protocol)."""
    p = Path(path)
    proto = parse_protocol(read_toml(p), str(p))
    return proto, hashlib.sha256(p.read_bytes()).hexdigest()[:16]


def parse_protocol(data: object, source: str) -> Protocol:
    """A protocol from its file's data (or from the bus), every problem listed with its step."""
    try:
        return Protocol.model_validate(data)
    except ValidationError as exc:
        raise BadInput(f"{source}: {len(exc.errors())} problem(s):\n" + "\n".join(_problems(exc, data)),
                       field="steps") from exc


def _problems(exc: ValidationError, data: object) -> list[str]:
    """Every error as 'step N (kind): field: rule' (steps count from 1, as the operator reads the file)."""
    out = []
    steps = data.get("steps") if isinstance(data, dict) else None
    for err in exc.errors(include_url=False):
        loc = list(err["loc"])
        if len(loc) >= 2 and loc[0] == "steps" and isinstance(loc[1], int):
            i = loc[1]
            kind = steps[i].get("kind", "?") if isinstance(steps, list) and isinstance(steps[i], dict) else "?"
            rest = [str(x) for x in loc[2:] if str(x) not in KINDS]
            where = f"step {i + 1} ({kind})" + (f": {'.'.join(rest)}" if rest else "")
            msg = err["msg"]
            if err["type"] == "union_tag_invalid":
                msg = f"unknown kind {kind!r} (one of: {', '.join(KINDS)})"
            out.append(f"  {where}: {msg}")
        else:
            out.append(f"  {'.'.join(str(x) for x in loc) or '(file)'}: {err['msg']}")
    return out
