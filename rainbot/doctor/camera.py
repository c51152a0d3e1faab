"""The camera, where the bench has one: its lens measured, and its pose fitted to the deck markers."""

from __future__ import annotations

from ..services.camera.cli import fit_deck, save_calibration
from ..services.camera.config import CameraConfig
from ..services.gantry.config import GantryConfig
from .core import Bench, Failed, Outcome, Result, step


@step("camera.pose", "The camera: its lens, and its pose from the deck markers", safety=False,
      needs=("printer.home",), moves="with a camera on the frame: the carriage to X's minimum and the top, the bed "
      "to mid-travel, out of the markers' way")
def pose(bench: Bench) -> Result:
    if "camera" not in bench.config.services:
        return Result(Outcome.SKIPPED, "no camera on this bench (services has no 'camera')")
    cam = CameraConfig.of(bench.config)
    if cam.lens is None:
        raise Failed("the lens is not measured: hold the ChArUco board under the camera and run `rainbot-svc camera "
                     "calibrate-lens -c BENCH.toml` (it saves [camera.lens]), then repeat")
    bench.state_of("camera", "the camera's stream")
    if cam.mount == "frame":  # it sees all of the bed's markers only with the carriage aside (docs/devices.md)
        lim = GantryConfig.of(bench.config).limits
        bench.lab.gantry.move_to(lim.x.min, (lim.y.min + lim.y.max) / 2, lim.z.max)
    cal = fit_deck(bench.lab)
    save_calibration(bench.config_path, cal)
    return Result(Outcome.PASSED, f"pose fitted to {cal.markers} deck markers, residual {cal.residual_mm:.2f} mm RMS, "
                  f"saved in {bench.config_path} [camera.calibration]", {"residual_mm": cal.residual_mm})
