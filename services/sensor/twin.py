"""How the twin draws the colour sensors: each sensor's channels as one plot entity, a line a channel, at
most ten readings a second (sensors stream fast; the bus log keeps every reading)."""

from __future__ import annotations

from typing import Any

READING_DRAW_S = 0.1


def draw(scene: Any, kind: str, data: dict[str, Any], t_s: float) -> bool:
    if kind != "reading":
        return False
    name = str(data["sensor"])
    channels = tuple(str(c) for c in data["channels"])
    if len(channels) != len(data["counts"]):
        raise ValueError("a reading's channels and counts differ in number")
    if scene.every(f"sensor/{name}", t_s, READING_DRAW_S):
        scene.plot_lines(f"plots/sensor/{name}", channels, data["counts"])
    return True
