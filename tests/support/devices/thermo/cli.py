"""`rainbot-svc thermo`."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from rainbot.cli import add_service

    add_service(sub, "thermo")
