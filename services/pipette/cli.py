"""`rainbot-svc pipette` and `rainbot-svc calibrate gravimetric`."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_service
    from . import calibrate

    add_service(sub, "pipette")
    calibrate.register(sub)
