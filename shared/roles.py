"""The bus's users on a secured bench (`rainbot-svc secure init`): each connects as its role, and the router's
access control enforces what each may do (rainbot/secure.py writes the rules from this table; the lab
client refuses at once what the router would drop in silence)."""

from __future__ import annotations

DEVICES = ("gantry", "pipette", "sensor", "camera", "bench")  # each device service as itself (bench: the simulator)
PEOPLE = ("operator", "viewer")
ROLES = (*DEVICES, *PEOPLE, "console", "gate", "twin")

# The commands a role may send, as (service, verb) ("*": any); operators may send every command. A stop
# never waits for a privilege: everyone may e-stop (not a command) and pause a run. The console may ask
# the gate, which holds the operators' logins and may send the verbs the console offers an operator.
STOP = (("run", "pause"),)
OPERATOR_VERBS = (("*", "reset"), ("run", "resume"), ("run", "abort"), ("run", "pause"), ("ceid", "approve"),
                  ("ceid", "reject"), ("ceid", "edit"), ("gantry", "home"), ("gantry", "to_well"))
COMMANDS: dict[str, tuple[tuple[str, str], ...]] = {
    "viewer": STOP, "twin": STOP, "console": (*STOP, ("gate", "*")), "gate": OPERATOR_VERBS,
    **{d: () for d in DEVICES},
}


def may_call(role: str | None, service: str, verb: str) -> bool:
    """Whether `role` may send `service/verb` (no role: an unsecured bench, where anyone may)."""
    if role is None or role not in COMMANDS:
        return True
    return any(s in ("*", service) and v in ("*", verb) for s, v in COMMANDS[role])
