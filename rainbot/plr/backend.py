"""A PyLabRobot backend for rainbot's bench: one channel, a timed-relay pipette on a 3D printer.

    lh = LiquidHandler(backend=RainbotBackend("bench.toml"), deck=RainbotBackend.deck_for("bench.toml"))
    await lh.setup()
    await lh.pick_up_tips(lh.deck.get_resource("tips")["A1"])
    ...

Each operation is one of a live run of the cell's run service (services/run/: the script holds the run's client
token, the service runs each operation on the deck it owns): the same e-stop, latches, dead-man lease, tracked
deck and run log as any rainbot run. If the script dies or goes silent, the run pauses at the operation in hand
and nothing more moves until an operator says. What PyLabRobot asks that this pipette cannot do is refused,
before anything moves, with PyLabRobot's own error types where it has one: several channels or the 96-head, a
flow rate, an offset or a liquid height (positions come from the rainbot deck), a partial dispense (the press
delivers all it drew), a tip returned to its rack (tips go to the waste).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pylabrobot.liquid_handling.backends.backend import LiquidHandlerBackend
from pylabrobot.liquid_handling.standard import Drop, Pickup, SingleChannelAspiration, SingleChannelDispense
from pylabrobot.resources import Coordinate, Deck, Tip, Trash
from pylabrobot.resources.errors import HasTipError, NoTipError, TooLittleLiquidError, TooLittleVolumeError

from ..lab import Lab
from ..lab import transfer as t
from ..services.pipette.config import PipetteConfig
from ..shared.config import BenchConfig, load_config
from ..shared.errors import Refused
from .deck import PlrView


def _only(what: str, why: str) -> NotImplementedError:
    return NotImplementedError(f"rainbot: {what}: {why}")


def _cannot(what: str, why: str) -> Any:
    """An operation PyLabRobot's backend must have and this bench cannot do: refused, saying why."""

    async def refuse(self: Any, *_args: Any, **_kwargs: Any) -> None:
        raise _only(what, why)

    return refuse


class RainbotBackend(LiquidHandlerBackend):
    def __init__(self, config: str | Path | BenchConfig, name: str = "pylabrobot") -> None:
        super().__init__()
        self.config = config if isinstance(config, BenchConfig) else load_config(config)
        self.name = name
        self.lab: Lab | None = None
        self.run: Any = None  # the live run on the run service (services/run/client.py)
        self.view: PlrView | None = None
        self.held: tuple[str, float] | None = None  # what the tip holds: the source's ref and uL

    @staticmethod
    def deck_for(config: str | Path | BenchConfig) -> Deck:
        """The PyLabRobot deck of this bench's deck, as its run service has it now (its tips and volumes)."""
        cfg = config if isinstance(config, BenchConfig) else load_config(config)
        with Lab.connect(cfg) as lab:
            return PlrView(lab.deck).deck

    # ----------------------------------------------------------------- set-up
    @property
    def num_channels(self) -> int:
        return 1

    async def setup(self) -> None:
        await super().setup()
        if self.run is not None:
            await self.stop()
        self.lab = Lab.connect(self.config)
        self.view = PlrView(self.lab.deck)
        for name in self.view.ref:  # the deck the script was given must be this bench's
            if not self.deck.has_resource(name):
                raise ValueError(f"rainbot: the LiquidHandler's deck has no {name!r}: give it "
                                 "RainbotBackend.deck_for(config)")
        # Returns once the run has started: homed, and what an earlier run left on the cone cleared (booked).
        self.run = self.lab.run.live(self.name)
        self.held = None

    @property
    def log_path(self) -> Path | None:
        """The run's log, on the run service's host."""
        return Path(self.run.log) if self.run is not None else None

    async def stop(self) -> None:
        if self.run is not None:
            self.run.close()
            self.run = None
        if self.lab is not None:
            self.lab.close()
            self.lab = None

    # ----------------------------------------------------------------- checks before anything moves
    def _lab(self) -> Lab:
        if self.lab is None or self.run is None:
            raise RuntimeError("rainbot: not set up (await lh.setup())")
        return self.lab

    @staticmethod
    def _one(ops: list[Any], use_channels: list[int]) -> Any:
        if len(ops) != 1 or use_channels != [0]:
            raise _only(f"channels {use_channels}", "this pipette has one channel (0)")
        return ops[0]

    @staticmethod
    def _plain(op: Any) -> None:
        if op.offset != Coordinate.zero():
            raise _only("an offset", "positions come from the rainbot deck's wells")
        for name in ("flow_rate", "liquid_height", "blow_out_air_volume", "mix"):
            if getattr(op, name, None) is not None:
                raise _only(name.replace("_", " "), "the press is a timed relay: it draws what it is timed for, "
                            "at the depth the tracked volume gives, and blows out all of it")

    def _do(self, op: dict[str, Any]) -> dict[str, Any]:
        """One operation as the run's next unit (in the run service); then PyLabRobot's trackers as the tracked
        deck has it."""
        lab = self._lab()
        assert self.view is not None and self.run is not None
        try:
            return self.run.do(op)
        finally:
            self.view.sync(lab.deck, self.deck)

    def _well(self, resource: Any) -> Any:
        assert self.view is not None and self.lab is not None
        try:
            return self.lab.deck.well(self.view.well(resource.name))
        except KeyError:
            raise _only(f"{resource.name!r}", "not a well of this bench's deck") from None

    # ----------------------------------------------------------------- operations
    async def pick_up_tips(self, ops: list[Pickup], use_channels: list[int]) -> None:
        lab = self._lab()
        op = self._one(ops, use_channels)
        self._plain(op)
        tip = self._well(op.resource)
        if (st := lab.state("pipette")) is not None and st.data.get("tip"):
            raise HasTipError("rainbot: the cone already holds a tip")
        if tip.ref in lab.deck.used_tips:
            raise NoTipError(f"rainbot: {tip.ref} was used (the tracked deck): refill the rack "
                             "(rainbot-svc deck refill-tips)")
        self._do({"kind": "pick_up_tip", "tip": tip.ref})

    async def aspirate(self, ops: list[SingleChannelAspiration], use_channels: list[int]) -> None:
        lab = self._lab()
        op = self._one(ops, use_channels)
        self._plain(op)
        src = self._well(op.resource)
        pc = PipetteConfig.of(lab.config)
        if self.held is not None:
            raise _only("a second aspiration", f"the tip holds {self.held[1]:g} uL: dispense it first")
        if not pc.min_ul <= op.volume <= pc.max_ul:
            raise _only(f"{op.volume:g} uL", f"outside the pipette's range {pc.min_ul:g}-{pc.max_ul:g} uL")
        try:
            t.check_source(src, op.volume)
        except Refused as exc:
            raise TooLittleLiquidError(f"rainbot: {exc.message}") from None
        got = self._do({"kind": "aspirate", "source": src.ref, "volume_ul": float(op.volume)})["drawn_ul"]
        self.held = (src.ref, got)

    async def dispense(self, ops: list[SingleChannelDispense], use_channels: list[int]) -> None:
        self._lab()
        op = self._one(ops, use_channels)
        self._plain(op)
        dst = self._well(op.resource)
        if self.held is None:
            raise TooLittleLiquidError("rainbot: the tip holds nothing to dispense")
        got = self.held[1]
        if abs(op.volume - got) > max(0.02 * got, 1.0):
            raise _only(f"dispensing {op.volume:g} of the {got:g} uL held", "the press delivers all it drew")
        try:
            t.check_destination(dst, got)
        except Refused as exc:
            raise TooLittleVolumeError(f"rainbot: {exc.message}") from None
        self._do({"kind": "dispense", "destination": dst.ref})
        self.held = None

    async def drop_tips(self, ops: list[Drop], use_channels: list[int]) -> None:
        self._lab()
        op = self._one(ops, use_channels)
        if not isinstance(op.resource, Trash):
            raise _only("returning a tip to a rack", "this pipette ejects into the waste: use lh.discard_tips()")
        self._do({"kind": "drop_tip"})  # what the tip held is booked into the waste, out of its source
        self.held = None

    def can_pick_up_tip(self, channel_idx: int, tip: Tip) -> bool:
        return channel_idx == 0

    # ----------------------------------------------------------------- what one channel on a printer cannot do
    pick_up_tips96 = drop_tips96 = aspirate96 = dispense96 = _cannot("the 96-head", "this pipette has one channel")
    pick_up_resource = move_picked_up_resource = drop_resource = _cannot("moving labware", "the bench has no gripper")

    # ----------------------------------------------------------------- the channel moved by hand
    async def move_channel_x(self, channel: int, x: float) -> None:
        await self._move(channel, x=x)

    async def move_channel_y(self, channel: int, y: float) -> None:
        await self._move(channel, y=y)

    async def move_channel_z(self, channel: int, z: float) -> None:
        await self._move(channel, z=z)

    async def _move(self, channel: int, **axis: float) -> None:
        """One axis to a printer coordinate (mm), the others where they are; the gantry refuses it unhomed,
        outside the travel or through labware."""
        self._lab()
        if channel != 0:
            raise _only(f"channel {channel}", "this pipette has one channel (0)")
        self._do({"kind": "move_to", **{k: float(v) for k, v in axis.items()}})
