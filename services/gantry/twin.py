"""How the twin draws the gantry: its state moves the carriage (on a bed slinger, the bed) and draws the
plot, the trail and the commanded point; its G-code lines are the bus log's alone (a line a piece of
motion is nothing to look at)."""

from __future__ import annotations

from typing import Any


def draw(scene: Any, kind: str, data: dict[str, Any], t_s: float) -> bool:
    if kind == "state":
        scene.gantry_state(data["data"], t_s)
        return True
    return kind == "gcode"
