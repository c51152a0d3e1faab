"""The pipette's guardian path: every relay off on the board directly, when the service is dead or hung."""

from __future__ import annotations

from .config import PipetteConfig
from .relay import make_board


def halt(config) -> str:  # config: BenchConfig
    board = make_board(PipetteConfig.of(config))
    board.open()
    try:
        board.all_off()  # confirmed by the board's read-back where it has one; DeviceError names a relay left on
    finally:
        board.close()
    return f"every relay off on the {PipetteConfig.of(config).driver} board"
