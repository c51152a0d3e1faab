"""`rainbot-svc bench`."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_config

    p = sub.add_parser("bench", help="run the simulated bench (printer, relay board, sensors on ptys)")
    add_config(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ...shared.config import load_config
    from .service import BenchService

    return BenchService(load_config(args.config)).run()
