"""The pipette's guardian path: every relay off on the board directly, when the service is dead or hung."""

from __future__ import annotations

from .relay import make_board


def halt(config) -> str:  # config: BenchConfig
    board = make_board(config.pipette)
    board.open()
    try:
        board.all_off()  # confirmed by the board's read-back where it has one; DeviceError names a relay left on
    finally:
        board.close()
    return f"every relay off on the {config.pipette.driver} board"
