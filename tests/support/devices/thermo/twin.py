"""How the twin draws the thermometer: each temperature it streams as a point of its plot."""

from __future__ import annotations

from typing import Any


def draw(scene: Any, kind: str, data: dict[str, Any], t_s: float) -> bool:
    if kind != "temperature":
        return False
    scene.plot_lines("plots/thermo", ("celsius",), [float(data["celsius"])])
    return True
