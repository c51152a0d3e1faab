"""rainbot as a PyLabRobot backend (the `plr` extra): `LiquidHandler(backend=RainbotBackend(config),
deck=RainbotBackend.deck_for(config))` runs PyLabRobot's own API on the bench (docs/plr.md)."""

from .backend import RainbotBackend
from .deck import PlrView

__all__ = ["PlrView", "RainbotBackend"]
