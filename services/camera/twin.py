"""How the twin draws the camera: its frames in the camera panel; the carriage's position it measured
against the commanded one, per axis, and as a point beside the drawn carriage."""

from __future__ import annotations

from typing import Any

import rerun as rr


def draw(scene: Any, kind: str, data: dict[str, Any], t_s: float) -> bool:
    if kind == "frame":
        scene.rec.log("camera/image", rr.EncodedImage(contents=data["jpeg"], media_type="image/jpeg"))
        return True
    if kind != "position":
        return False
    commanded, measured = data.get("commanded"), data.get("measured")
    for i, axis in enumerate("xy"):
        if commanded is not None:
            scene.plot(f"plots/camera/{axis}_commanded", commanded[i])
        if measured is not None:
            scene.plot(f"plots/camera/{axis}_measured", measured[i])
    if data.get("residual_mm") is not None:
        scene.plot("plots/camera/residual", data["residual_mm"])
    if measured is not None and commanded is not None:
        scene.rec.log("bench/deck/camera_measured", rr.Points3D([[measured[0], measured[1], commanded[2]]],
                                                              radii=3.0, colors=[(255, 60, 200)]))
    return True
