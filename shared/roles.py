"""The bus's users on a secured bench (`rainbot-svc secure init`): each connects as its role, and the router's
access control enforces what each may do (rainbot/secure.py writes the rules from these; the lab client
refuses at once what the router would drop in silence). A service's role is what its package declares
(shared/registry.py: `device`, `sends`, `watches`), so a new device package is a role with no list edited."""

from __future__ import annotations

import functools

PEOPLE = ("operator", "viewer")

# A stop never waits for a privilege: everyone may e-stop (not a command) and pause a run. Operators may
# send every command; the gate sends, for a logged-in operator, the verbs the console offers one.
STOP = (("run", "pause"),)
OPERATOR_VERBS = (("*", "reset"), ("run", "resume"), ("run", "abort"), ("run", "pause"), ("run", "start"),
                  ("run", "remove"), ("ceid", "approve"),
                  ("ceid", "reject"), ("ceid", "edit"), ("gantry", "home"), ("gantry", "to_well"),
                  ("doctor", "answer"))


@functools.cache
def services() -> tuple:  # -> tuple[ServiceInfo, ...]
    from .registry import all_services

    return tuple(all_services())


def devices() -> tuple[str, ...]:
    """The device services (each as itself; `bench`: the simulator)."""
    return tuple(s.name for s in services() if s.device)


def roles() -> tuple[str, ...]:
    return (*(s.name for s in services()), *PEOPLE)


def commands() -> dict[str, tuple[tuple[str, str], ...]]:
    """The commands each role but the operator may send, as (service, verb) ("*": any)."""
    return {"viewer": STOP, **{s.name: s.sends for s in services()}}


def may_call(role: str | None, service: str, verb: str) -> bool:
    """Whether `role` may send `service/verb` (no role: an unsecured bench, where anyone may)."""
    if role is None:  # before the packages are read: an unsecured bench's every call comes here
        return True
    allowed = commands()
    if role not in allowed:
        return True
    return any(s in ("*", service) and v in ("*", verb) for s, v in allowed[role])
