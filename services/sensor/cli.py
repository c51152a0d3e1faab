"""`rainbot-svc sensor`."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_config

    p = sub.add_parser("sensor", help="run the sensor service (AS7341 bridge over the mixing vessel)")
    add_config(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ...shared.config import load_config
    from .service import SensorService

    return SensorService(load_config(args.config)).run()
