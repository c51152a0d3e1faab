"""How the twin draws the pipette: its state is the tip on the cone (and what it holds) and the relays; a
timed relay pulse, too short for a state to show, is drawn from its actuation event where it happened."""

from __future__ import annotations

from typing import Any


def draw(scene: Any, kind: str, data: dict[str, Any], t_s: float) -> bool:
    if kind == "state":
        scene.pipette_state(data["data"])
        return True
    if kind == "event" and data["kind"] == "actuation":
        scene.relay_pulse(data["data"], scene.t_ns)
        return True
    return False
