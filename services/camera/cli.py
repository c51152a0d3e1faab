"""`rainbot-svc camera` (the service), `camera calibrate-lens` (measure and save the lens from a ChArUco board) and
`camera calibrate` (fit and save the deck calibration)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_config

    p = sub.add_parser("camera", help="run the camera service (a webcam over the deck: the carriage's measured "
                       "position); `camera calibrate` fits and saves its calibration",
                       description="Without ACTION: run the camera service. `calibrate`: ask the running camera "
                       "service to fit image -> printer X/Y to the deck markers (park the carriage out of their way, "
                       "e.g. homed), print the residual, and save it into the bench config (--dry-run: only print).")
    p.add_argument("action", nargs="?", choices=("calibrate", "calibrate-lens"),
                   help="calibrate: fit and save the deck calibration; calibrate-lens: measure and save the lens "
                   "from views of the ChArUco board (first, and again after changing the camera or its resolution)")
    p.add_argument("--frames", type=int, default=10, help="frames averaged by calibrate (1-200)")
    p.add_argument("--views", type=int, default=15, help="board views gathered by calibrate-lens (5-60)")
    p.add_argument("--dry-run", action="store_true", help="calibrate: print, do not save")
    add_config(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ...shared.config import load_config

    if args.action is None:
        from .service import CameraService

        return CameraService(load_config(args.config)).run()
    _check_saving(args)
    return calibrate_lens(args) if args.action == "calibrate-lens" else calibrate(args)


def _check_saving(args: argparse.Namespace) -> None:
    from pathlib import Path

    from ...shared.errors import BadInput
    from ...shared.model import read_toml

    if not args.dry_run:
        if not args.config:
            raise BadInput("--config: the bench config to save the calibration into (or --dry-run)", field="config")
        if "include" in read_toml(Path(args.config)):
            raise BadInput(f"--config: {args.config} includes another file; save into the bench config itself "
                           "(the file it includes), or use --dry-run", field="config")


def calibrate_lens(args: argparse.Namespace) -> int:
    from ...lab import Lab
    from ...shared.config import load_config
    from .config import CameraConfig, Lens

    print(f"camera: hold the ChArUco board under the camera and move it between views (places, heights, tilts): "
          f"{args.views} views")
    with Lab.connect(args.config) as lab:
        lens = Lens.model_validate(lab.call("camera", "calibrate_lens", timeout=3700, views=args.views))
    print(f"camera: lens fx {lens.fx:.1f} fy {lens.fy:.1f} px, centre {lens.cx:.1f}, {lens.cy:.1f}, distortion "
          f"k1 {lens.k1:.4f} k2 {lens.k2:.4f} p1 {lens.p1:.5f} p2 {lens.p2:.5f} k3 {lens.k3:.4f}; reprojection "
          f"error {lens.rms_px:.3f} px on {lens.width}x{lens.height}")
    if not args.dry_run:
        cfg = load_config(args.config)
        cam = CameraConfig.of(cfg)
        cam.lens, cam.calibration = lens, None  # the deck fit was made with the old lens
        cfg.save(args.config)
        print(f"camera: lens saved in {args.config} ([camera.lens]); now fit the deck: rainbot-svc camera calibrate")
    return 0


def calibrate(args: argparse.Namespace) -> int:
    from ...lab import Lab

    with Lab.connect(args.config) as lab:
        cal = fit_deck(lab, args.frames)
    x, y, z = cal.camera_mm
    print(f"camera: calibrated on {cal.markers} deck markers, residual {cal.residual_mm:.3f} mm RMS; "
          f"the camera is at X {x:.1f}, Y {y:.1f}, {z:.1f} mm above the deck")
    if not args.dry_run:
        save_calibration(args.config, cal)
        print(f"camera: calibration saved in {args.config} ([camera.calibration])")
    return 0


def fit_deck(lab: Any, frames: int = 10) -> Any:
    """The camera service's fit of its pose to the deck markers, validated as the config stores it."""
    from .config import Calibration

    return Calibration.model_validate(lab.call("camera", "calibrate", timeout=120, frames=frames))


def save_calibration(config: str | Path, cal: Any) -> None:
    from ...shared.config import load_config
    from .config import CameraConfig

    cfg = load_config(config)
    CameraConfig.of(cfg).calibration = cal
    cfg.save(config)
