"""`rainbot-svc balance`."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_service

    add_service(sub, "balance")
