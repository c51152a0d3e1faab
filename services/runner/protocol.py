"""Protocol files: a TOML list of steps, validated as a whole (every problem listed) before anything moves.

    name = "RYB proof of concept"
    [[steps]]
    kind = "transfer"
    source = "red"
    destination = "mix"
    volume_ul = 300
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, ValidationError

from ...shared.errors import BadInput
from ...shared.model import Model, read_toml


class Transfer(Model):
    kind: Literal["transfer"]
    source: str
    destination: str
    volume_ul: float = Field(gt=0)


class Mix(Model):
    """Stir the sensor vessel for `seconds`."""

    kind: Literal["mix"]
    seconds: float = Field(gt=0, le=3600)


class Measure(Model):
    kind: Literal["measure"]
    name: str = Field(min_length=1, description="the result's name in the run log and summary")
    n: int = Field(5, ge=1, le=100)
    sensor: Literal["as7341", "gy33", "tcs34725"] | None = None
    ryb: bool = Field(False, description="compare measured with expected R/Y/B % of the vessel's dyes")


class Wait(Model):
    kind: Literal["wait"]
    seconds: float = Field(gt=0, le=86400)


class Pause(Model):
    """Wait for the operator (`rainbot-svc run-ctl resume`), showing the message."""

    kind: Literal["pause"]
    message: str = Field(min_length=1)


class Empty(Model):
    """Drain the sensor vessel (to its residual); with rinse_ul, rinse with water and drain again."""

    kind: Literal["empty"]
    rinse_ul: float = Field(0.0, ge=0)


class Fill(Model):
    """Pump water into the sensor vessel."""

    kind: Literal["fill"]
    volume_ul: float = Field(gt=0)


class Blank(Model):
    """Dark and blank references of the vessel's current (clear) contents."""

    kind: Literal["blank"]
    n: int = Field(10, ge=1, le=100)


class ReferenceDye(Model):
    """The vessel holds a known dilution of one dye now: store its absorbance per unit fraction (for RYB)."""

    kind: Literal["reference_dye"]
    dye: Literal["red", "yellow", "blue"]
    n: int = Field(10, ge=1, le=100)


Step = Annotated[Transfer | Mix | Measure | Wait | Pause | Empty | Fill | Blank | ReferenceDye,
                 Field(discriminator="kind")]
KINDS = ("transfer", "mix", "measure", "wait", "pause", "empty", "fill", "blank", "reference_dye")


class Protocol(Model):
    name: str = Field(min_length=1)
    description: str = ""
    vessel: str = "mix"  # the stirred, sensed vessel that empty/fill/mix/measure act on
    ryb_tolerance_pp: float = Field(2.0, gt=0)  # the RYB check passes when the mean absolute error is within this
    steps: list[Step] = Field(min_length=1)


def load_protocol(path: str | Path) -> tuple[Protocol, str]:
    """The validated protocol and its digest (a resumed run must be the same protocol)."""
    p = Path(path)
    data = read_toml(p)
    try:
        proto = Protocol.model_validate(data)
    except ValidationError as exc:
        raise BadInput(f"{p}: {len(exc.errors())} problem(s):\n" + "\n".join(_problems(exc, data)),
                       field="steps") from exc
    return proto, hashlib.sha256(p.read_bytes()).hexdigest()[:16]


def _problems(exc: ValidationError, data: dict) -> list[str]:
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
