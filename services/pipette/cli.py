"""`rainbot-svc pipette`."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_service

    add_service(sub, "pipette", "run the pipette service (relay board: plunger, eject, stirrer, pumps)",
                "rainbot.services.pipette.service:PipetteService")
