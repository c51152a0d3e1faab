"""Who sent a message: the key it arrived on, never a name written inside it.

On a secured bench the router lets each device put, reply and declare only on its own keys
(rainbot/secure.py), so a sample's or a reply's key expression is its sender. Every consumer of acks,
states, events and leases (the lab client and so `status` and `estop`, the engine, the console, the
twin, the fleet coordinator, the actuators' dead-man) reads the sender here, in one way. A payload
that names someone else (`service`, a lease's `holder`) is a forgery: dropped, counted, and logged as
a security event on the `rainbot.security` logger; nothing else of it is looked at.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from dataclasses import dataclass
from typing import TypeVar

from . import messages as m
from .keys import PREFIX

log = logging.getLogger("rainbot.security")

M = TypeVar("M", bound=m.Message)

LOG_EVERY = 100  # a flood of forgeries is logged at its first and then every LOG_EVERY-th, per key


@dataclass(frozen=True)
class Sender:
    cell: str
    service: str  # the service (state, event, cmd, estop, alive keys) or the lease's holder


def sender(key: object) -> Sender | None:
    """The cell and service a key of the bus contract belongs to (docs/keys.md); None for any other key."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != PREFIX or not parts[1] or not parts[2]:
        return None
    if parts[2] in ("estop", "alive", "lease"):
        return Sender(parts[1], parts[3]) if len(parts) == 4 and parts[3] else None
    return Sender(parts[1], parts[2])


class Forgeries:
    """What this process dropped as forged: a count per key it arrived on."""

    def __init__(self) -> None:
        self.by_key: Counter[str] = Counter()
        self._lock = threading.Lock()

    @property
    def total(self) -> int:
        return sum(self.by_key.values())

    def note(self, key: str, claimed: str, what: str) -> None:
        with self._lock:
            self.by_key[key] += 1
            n = self.by_key[key]
        if n == 1 or n % LOG_EVERY == 0:
            log.warning("security: dropped a %s on %s that names %r, not the sender its key names (%d from this key)",
                        what, key, claimed, n)


FORGERIES = Forgeries()


def claimed(msg: m.Message) -> str | None:
    """The name a message gives for its sender, where its schema has one."""
    for attr in ("service", "holder"):
        name = getattr(msg, attr, None)
        if isinstance(name, str):
            return name
    return None


def vouched(key: object, msg: M) -> tuple[Sender, M] | None:
    """The message with its sender, as the key says; None (counted and logged) when the key is not one of
    the contract's or the payload names another sender."""
    who = sender(key)
    name = claimed(msg)
    if who is None or (name is not None and name != who.service):
        FORGERIES.note(str(key), str(name), type(msg).__name__)
        return None
    return who, msg


def received(key: object, payload: bytes, model: type[M], encoding: object = None) -> tuple[Sender, M] | None:
    """Decode a sample's or a reply's payload (BadInput when it is not a valid `model`) and vouch for it."""
    return vouched(key, m.decode(payload, model, encoding))
