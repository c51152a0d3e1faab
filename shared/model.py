"""The one way outside files (TOML, CSV) become typed objects: validate, or name the field and rule."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from .errors import BadInput, from_validation


class Model(BaseModel):
    """Base for config-like files: unknown keys are errors (a typo must not be silently ignored)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, validate_default=True)


T = TypeVar("T", bound=BaseModel)


def read_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise BadInput(f"{p}: file not found", field=str(p)) from exc
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"{p}: not valid TOML: {exc}", field=str(p)) from exc


def validate(model: type[T], data: Any, source: str) -> T:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        err = from_validation(exc)
        raise BadInput(f"{source}: {err.message}", field=err.field) from exc
