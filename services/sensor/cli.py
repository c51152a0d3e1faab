"""`rainbot-svc sensor`."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_service

    add_service(sub, "sensor", "run the sensor service (AS7341 bridge over the mixing vessel)",
                "rainbot.services.sensor.service:SensorService")
