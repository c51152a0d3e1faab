"""`rainbot-svc pipette`."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_config

    p = sub.add_parser("pipette", help="run the pipette service (relay board: plunger, eject, stirrer, pumps)")
    add_config(p)
    p.set_defaults(func=run)



def run(args: argparse.Namespace) -> int:
    from ...shared.config import load_config
    from .service import PipetteService

    return PipetteService(load_config(args.config)).run()

