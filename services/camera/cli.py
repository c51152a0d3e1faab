"""`rainbot-svc camera` (the service) and `rainbot-svc camera calibrate` (fit and save the calibration)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_config

    p = sub.add_parser("camera", help="run the camera service (a webcam over the deck: the carriage's measured "
                       "position); `camera calibrate` fits and saves its calibration",
                       description="Without ACTION: run the camera service. `calibrate`: ask the running camera "
                       "service to fit image -> printer X/Y to the deck markers (park the carriage out of their way, "
                       "e.g. homed), print the residual, and save it into the bench config (--dry-run: only print).")
    p.add_argument("action", nargs="?", choices=("calibrate",), help="calibrate: fit and save the calibration")
    p.add_argument("--frames", type=int, default=10, help="frames averaged by calibrate (1-200)")
    p.add_argument("--dry-run", action="store_true", help="calibrate: print, do not save")
    add_config(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ...shared.config import load_config

    if args.action is None:
        from .service import CameraService

        return CameraService(load_config(args.config)).run()
    return calibrate(args)


def calibrate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ...lab import Lab
    from ...shared.config import load_config
    from ...shared.errors import BadInput
    from ...shared.model import read_toml
    from .config import Calibration, CameraConfig

    if not args.dry_run:
        if not args.config:
            raise BadInput("--config: the bench config to save the calibration into (or --dry-run)", field="config")
        if "include" in read_toml(Path(args.config)):
            raise BadInput(f"--config: {args.config} includes another file; save into the bench config itself "
                           "(the file it includes), or use --dry-run", field="config")
    with Lab.connect(args.config) as lab:
        cal = Calibration.model_validate(lab.call("camera", "calibrate", timeout=120, frames=args.frames))
    x, y, z = cal.camera_mm
    print(f"camera: calibrated on {cal.markers} deck markers, residual {cal.residual_mm:.3f} mm RMS; "
          f"the camera is at X {x:.1f}, Y {y:.1f}, {z:.1f} mm above the deck")
    if not args.dry_run:
        cfg = load_config(args.config)
        CameraConfig.of(cfg).calibration = cal
        cfg.save(args.config)
        print(f"camera: calibration saved in {args.config} ([camera.calibration])")
    return 0
