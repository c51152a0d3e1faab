"""Typed errors shared by services and clients; each carries a machine-readable code."""

from __future__ import annotations

from pydantic import ValidationError


class RainbotError(Exception):
    """Base error. `kind` is its family, `code` the specific reason (default: the kind); `field` names
    the input at fault, if any."""

    kind = "error"

    def __init__(self, message: str, *, code: str | None = None, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.code = code or self.kind
        self.field = field

    def __str__(self) -> str:
        return f"[{self.code}] {self.message}"


class BadInput(RainbotError):
    """Malformed or out-of-range input from outside (bus, file, serial, HTTP)."""

    kind = "bad_input"


class Refused(RainbotError):
    """A well-formed command that the device's state forbids (not homed, no tip, latched...)."""

    kind = "refused"


class EStopped(Refused):
    """The service is latched by an e-stop: motion is refused until reset."""

    kind = "estopped"


class DeviceError(RainbotError):
    """The device answered with an error or stopped answering."""

    kind = "device"


class CommandTimeout(RainbotError):
    kind = "timeout"


class NotAlive(RainbotError):
    kind = "not_alive"


def from_validation(exc: ValidationError, prefix: str = "") -> BadInput:
    """A pydantic error as one BadInput naming every failing field and its rule."""
    parts = []
    first_field = None
    for err in exc.errors(include_url=False):
        ctx = err.get("ctx") or {}
        if "field" in ctx:  # a nested model's error, re-raised with its own field and message (config sections)
            first_field = first_field or ctx["field"]
            parts.append(ctx["message"])
            continue
        # A tagged union's tag (written <tag>: shared/deck.py's drawn or defined labware) is not a field's name.
        loc = ".".join(str(p) for p in err["loc"] if not str(p).startswith("<")) or "(root)"
        loc = f"{prefix}{loc}" if prefix else loc
        first_field = first_field or loc
        parts.append(f"{loc}: {err['msg']}")
    return BadInput("; ".join(parts), field=first_field)


KINDS: dict[str, type[RainbotError]] = {
    c.kind: c for c in (RainbotError, BadInput, Refused, EStopped, DeviceError, CommandTimeout, NotAlive)
}


def error_for(kind: str, code: str, message: str, field: str | None = None) -> RainbotError:
    """Rebuild a typed error on the client side from a reply's kind and code."""
    cls = KINDS.get(kind, RainbotError)
    return cls(message, code=code, field=field)
