"""`rainbot-svc gantry`."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_config

    p = sub.add_parser("gantry", help="run the gantry service (Klipper or Moonraker printer)")
    add_config(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ...shared.config import load_config
    from .service import GantryService

    return GantryService(load_config(args.config)).run()
