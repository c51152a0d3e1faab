"""The lab client: a typed, synchronous Python API over the bus.

    with Lab.connect("bench.toml") as lab:
        lab.gantry.home()
        lab.transfer("red", "mix", 300)
        reading = lab.sensor.measure(n=5)

Every non-device component (CLI, the run service, campaigns, notebooks) commands the bench through it. The deck
is the run service's (services/run/): `lab.deck` is a view of it that refuses changes, and what changes the deck
(`lab.transfer`) is run there, as an operation of a live run this client holds while it lives.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from ..services.gantry.config import bench_deck
from ..shared import messages as m
from ..shared.bus import open_session
from ..shared.clock import Clock
from ..shared.config import BenchConfig, load_config
from ..shared.errors import CommandTimeout, NotAlive, RainbotError, Refused, error_for
from ..shared.identity import received
from ..shared.keys import ALL_CELLS_ALIVE, ALL_CELLS_ESTOPS, Keys, check_name
from ..shared.registry import is_actuator, resolve, service_info
from ..shared.roles import may_call

if TYPE_CHECKING:
    from ..services.gantry.client import GantryClient
    from ..services.pipette.client import PipetteClient
    from ..services.run.client import RunClient
    from ..services.sensor.client import SensorClient


@dataclass
class EStopResult:
    """What an e-stop reached. It is only `ok` when every actuator confirmed it latched: those the bench
    config declares (running or not) and any other that is alive."""

    acks: dict[str, m.EStopAck] = field(default_factory=dict)
    latency_ms: dict[str, float] = field(default_factory=dict)
    missing: set[str] = field(default_factory=set)  # alive, but no confirmation came
    down: dict[str, str] = field(default_factory=dict)  # declared actuators not running: what that means
    actuators: set[str] = field(default_factory=set)  # every service this e-stop had to latch
    dropped: list[str] = field(default_factory=list)  # keys of replies that confirm nothing: not an ack, or forged

    @property
    def unconfirmed(self) -> set[str]:
        """Actuators without a latched ack (down, silent, or answering unlatched)."""
        return {n for n in self.actuators if not (n in self.acks and self.acks[n].latched)}

    @property
    def ok(self) -> bool:
        """The one definition of an e-stop confirmed (the CLI's, the console's, a fleet's: `confirmed`)."""
        return not self.unconfirmed and not self.missing

    @property
    def waiting(self) -> set[str]:
        """Who could still confirm if asked again: running actuators without a latched ack, and the silent."""
        return (self.unconfirmed - set(self.down)) | self.missing

    def merged(self, later: EStopResult) -> EStopResult:
        """This round's answers and a later round's as one e-stop (asked again until every one confirmed); a
        later ack stands for its sender."""
        acks = {**self.acks, **later.acks}
        return EStopResult(acks=acks, latency_ms={**self.latency_ms, **later.latency_ms},
                           missing=(self.missing | later.missing) - set(acks),
                           down={n: why for n, why in {**self.down, **later.down}.items() if n not in acks},
                           actuators=self.actuators | later.actuators, dropped=self.dropped + later.dropped)


def confirmed(results: Mapping[str, EStopResult]) -> bool:
    """An e-stop of one cell or many is confirmed when each cell's is (EStopResult.ok)."""
    return all(r.ok for r in results.values())


class Lab:
    def __init__(self, config: BenchConfig, session: zenoh.Session, *, own_session: bool = True,
                 clock: Clock | None = None, deck_owner: Any = None) -> None:
        """`deck_owner`: the run service's own lab, whose deck is the one it owns (services/run/deckowner.py)."""
        self.config = config
        self.clock = clock or Clock.of(config)  # a test's own clock, or the bench's [clock]
        self.keys = Keys(config.cell)
        self.session = session
        self._own = own_session
        self._subs: list[Any] = []
        self._owner = deck_owner
        self._deck: Any = None
        self._deck_sub: Any = None
        self._live: Any = None  # the live run lab.transfer's operations go to (opened on the first)

    if TYPE_CHECKING:  # the frontends the shipped services declare, for type checkers only
        gantry: GantryClient
        pipette: PipetteClient
        sensor: SensorClient
        run: RunClient

    def __getattr__(self, name: str) -> Any:
        """A device's frontend (PyLabRobot-style), `lab.gantry`: the one its package declares (registry)."""
        info = None if name.startswith("_") else service_info(name)
        if info is None or info.client is None:
            raise AttributeError(f"Lab has no {name!r}: no service package declares a client by that name")
        frontend = resolve(info.client)(self)
        setattr(self, name, frontend)  # made once
        return frontend

    @classmethod
    def connect(cls, config: BenchConfig | str | Path | None = None, clock: Clock | None = None) -> Lab:
        cfg = config if isinstance(config, BenchConfig) else load_config(config)
        zc = cfg.zenoh.model_copy(update={"mode": "client" if cfg.zenoh.mode == "router" else cfg.zenoh.mode})
        return cls(cfg, open_session(zc), clock=clock)

    def close(self) -> None:
        if self._live is not None:
            try:
                self._live.close()
            except RainbotError:
                pass  # the run service went first: its run ends with it
            self._live = None
        for s in [*self._subs, *([self._deck_sub] if self._deck_sub else [])]:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs.clear()
        if self._own:
            self.session.close()

    def __enter__(self) -> Lab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------- the deck (tracked liquids, tips)
    @property
    def deck(self):  # -> Deck
        """The cell's tracked deck: the run service's own (in that service), or a view of it that refuses changes
        (kept as the service publishes it); with no run service on the bus, the deck files as they are on disk."""
        if self._owner is not None:
            return self._owner.deck
        if self._deck is None:
            self._deck = self._deck_view()
        return self._deck

    def _deck_view(self):  # -> Deck
        from ..shared.deck import NOT_OWNER, Deck, DeckSpec

        got = None
        try:
            for reply in self.session.get(self.keys.deck(), timeout=2.0):
                if reply.ok is not None:
                    got = received(reply.ok.key_expr, reply.ok.payload.to_bytes(), m.DeckSnapshot, reply.ok.encoding)
                    if got is not None:
                        break
        except zenoh.ZError:
            got = None
        if got is None:  # no run service: read the files (never written from here)
            return bench_deck(self.config)
        snap = got[1]
        spec = snap.spec
        from ..services.gantry.config import GantryConfig

        deck = Deck(DeckSpec.model_validate(snap.spec), GantryConfig.of(self.config).limits,
                    source=f"the run service of cell {self.config.cell}")
        deck.freeze(NOT_OWNER)
        deck.restore({"used": snap.used, "contents": snap.contents})

        def on_deck(sample: zenoh.Sample) -> None:
            try:
                new = received(sample.key_expr, sample.payload.to_bytes(), m.DeckSnapshot, str(sample.encoding))
            except RainbotError:
                return
            if new is None or self._deck is not deck:
                return
            if new[1].spec != spec:  # the owner read its deck file again: a new view on next use
                self._deck = None
                return
            deck.restore({"used": new[1].used, "contents": new[1].contents})

        self._deck_sub = self.session.declare_subscriber(self.keys.deck(), on_deck)
        return deck

    def apply_deck(self, snap: dict[str, Any] | None) -> None:
        """The deck as the run service answered an operation with it (this view is current at once)."""
        if snap and self._owner is None and self._deck is not None:
            self._deck.restore({"used": snap.get("used", []), "contents": snap.get("contents", {})})

    def reload_deck(self):  # -> Deck
        """The deck as its owner has it now (its file read again: a labware moved in it)."""
        if self._owner is not None:
            return self._owner.reload()
        if self._deck_sub is not None:
            self._deck_sub.undeclare()
            self._deck_sub = None
        self._deck = None
        return self.deck

    # ----------------------------------------------------------------- commands
    def call(self, service: str, verb: str, timeout: float = 30.0, **args: Any) -> dict[str, Any]:
        """Run `cmd/<verb>` on a service and wait for its outcome; raises the typed error it replies."""
        user = self.config.zenoh.user
        if not may_call(user, service, verb):  # the router would drop it silently: say so now, and why
            raise Refused(f"{service}/{verb}: the {user!r} role may read, e-stop and pause, not command this (log "
                          "in as an operator)", code="role")
        cmd = m.Command(args=args)
        replies = self.session.get(
            self.keys.cmd(service, verb), payload=m.encode(cmd), encoding=m.MSGPACK, timeout=timeout
        )
        for reply in replies:
            if reply.ok is not None:
                rep = m.decode(reply.ok.payload.to_bytes(), m.Reply, str(reply.ok.encoding))
                return rep.result
            raw = reply.err.payload.to_bytes()
            try:
                err = m.decode(raw, m.ErrorReply, str(reply.err.encoding))
            except RainbotError:
                raise RainbotError(f"{service}/{verb}: {raw[:200]!r}") from None
            raise error_for(err.kind, err.code, f"{service}/{verb}: {err.message}", err.field)
        if service not in self.alive():
            raise NotAlive(f"{service} is not running on cell {self.config.cell!r}")
        hint = f" (this bench checks access: may user {user!r} command {service}?)" if user else ""
        raise CommandTimeout(f"{service}/{verb}: no reply within {timeout:g} s{hint}")

    def alive(self) -> set[str]:
        out = set()
        for reply in self.session.liveliness().get(self.keys.all_alive, timeout=1.0):
            if reply.ok is not None:
                out.add(self.keys.service_of(reply.ok.key_expr))
        return out

    def _states(self, selector: str, timeout: float) -> dict[str, m.State]:
        """The states that answered `selector`, each under the service its reply's key names (identity.py)."""
        out: dict[str, m.State] = {}
        for reply in self.session.get(selector, timeout=timeout, target=zenoh.QueryTarget.ALL,
                                      consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is None:
                continue
            try:
                got = received(reply.ok.key_expr, reply.ok.payload.to_bytes(), m.State, reply.ok.encoding)
            except RainbotError:
                continue  # not a state: it says nothing of anyone
            if got is not None and got[0].cell == self.config.cell:
                out[got[0].service] = got[1]
        return out

    def state(self, service: str, timeout: float = 1.0) -> m.State | None:
        return self._states(self.keys.state(service), timeout).get(service)

    def status(self) -> dict[str, m.State | None]:
        """Every live service with its current state (None if it did not answer)."""
        states: dict[str, m.State | None] = dict.fromkeys(sorted(self.alive()))
        for name, st in self._states(self.keys.all_states, 1.0).items():
            if name in states:
                states[name] = st
        return states

    def latched(self) -> list[str]:
        """The live services an e-stop has latched (only actuators latch), sorted by name."""
        return sorted(n for n, st in self.status().items() if st is not None and st.estopped)

    def for_cell(self, cell: str) -> Lab:
        """This session's view of another cell, a bench beside this one on the same Zenoh network (the
        bench config's declared services are this cell's: another cell's are those alive)."""
        if cell == self.config.cell:
            return self
        cfg = self.config.model_copy(update={"cell": check_name("cell", cell), "services": []})
        return Lab(cfg, self.session, own_session=False)

    def cells(self) -> list[str]:
        """Every cell with a live service on the network, this one included."""
        found = {self.config.cell}
        for reply in self.session.liveliness().get(ALL_CELLS_ALIVE, timeout=1.0):
            if reply.ok is not None:
                found.add(str(reply.ok.key_expr).split("/")[1])
        return sorted(found)

    def estop(self, timeout: float = 1.0) -> EStopResult:
        """Fan-out e-stop to every service's e-stop queryable; reports who did not confirm."""
        res = self._acks(self.keys.all_estops, timeout).get(self.config.cell, EStopResult())
        self._judge(res)
        return res

    def estop_all_cells(self, timeout: float = 1.0) -> dict[str, EStopResult]:
        """One e-stop query to every service of every cell on the network; what each cell confirmed."""
        results = self._acks(ALL_CELLS_ESTOPS, timeout)
        for cell in self.cells():  # asked after the stop went out: nothing delays it
            self.for_cell(cell)._judge(results.setdefault(cell, EStopResult()))
        return results

    def _acks(self, selector: str, timeout: float) -> dict[str, EStopResult]:
        """One e-stop query on `selector`: the acks, grouped by the cell their keys name."""
        results: dict[str, EStopResult] = {}
        cmd = m.Command()
        t0 = time.perf_counter()
        replies = self.session.get(
            selector,
            payload=m.encode(cmd),
            encoding=m.MSGPACK,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
        )
        for reply in replies:
            if reply.ok is None:
                continue
            key = str(reply.ok.key_expr)
            try:
                got = received(key, reply.ok.payload.to_bytes(), m.EStopAck, reply.ok.encoding)
            except RainbotError:
                got = None  # not an ack: whoever sent it, it confirms nothing
            if got is None or key.split("/")[2] != "estop":
                results.setdefault(key.split("/")[1], EStopResult()).dropped.append(key)
                continue
            who, ack = got
            res = results.setdefault(who.cell, EStopResult())
            res.acks[who.service] = ack
            res.latency_ms[who.service] = (time.perf_counter() - t0) * 1000
        return results

    def _judge(self, res: EStopResult) -> None:
        """Who had to latch (declared or alive actuators) and who is missing or down, for this cell."""
        alive = self.alive()
        res.missing = alive - set(res.acks)
        declared = {n for n in self.config.services if is_actuator(n)}
        res.actuators = declared | {n for n, a in res.acks.items() if a.latched} | {n for n in alive if is_actuator(n)}
        for n in sorted(declared - alive - set(res.acks)):
            info = service_info(n)
            res.down[n] = info.when_down if info and info.when_down else f"{n} not running"

    def reset(self, service: str, timeout: float = 60.0) -> dict[str, Any]:
        return self.call(service, "reset", timeout=timeout)

    # ----------------------------------------------------------------- streams
    def subscribe(self, key: str, callback: Callable[[str, Any], None]) -> None:
        """Call `callback(key, decoded_map)` for every sample on `key` (a key expression)."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                data = m.raw_decode(sample.payload.to_bytes(), str(sample.encoding))
            except RainbotError:
                return
            callback(str(sample.key_expr), data)

        self._subs.append(self.session.declare_subscriber(key, on_sample))

    def put(self, key: str, msg: m.Message) -> None:
        self.session.put(key, m.encode(msg), encoding=m.MSGPACK)

    def sleep(self, seconds: float) -> None:
        """Wait `seconds` of bench time (the bench's clock: faster on a simulated bench)."""
        self.clock.sleep(seconds)

    # ----------------------------------------------------------------- composite operations
    def transfer(self, source: str, destination: str, volume_ul: float, on_stage: Any = None) -> dict[str, Any]:
        """Move `volume_ul` from one vessel/well to another with a fresh tip (see lab/transfer.py). In the run
        service it runs here; anywhere else it is an operation of this client's live run there."""
        if self._owner is None:
            step = {"kind": "transfer", "source": source, "destination": destination, "volume_ul": float(volume_ul)}
            return self.live().do({"kind": "step", "step": step})
        from .transfer import transfer

        return transfer(self, source, destination, volume_ul, on_stage)

    def live(self) -> Any:
        """This client's live run on the run service (opened on first use, closed with the lab): what it asks to
        change on the deck runs there, and pauses if this process dies or goes silent."""
        if self._live is None or self._live.ended:
            import os

            self._live = self.run.live(f"lab client (pid {os.getpid()})")
        return self._live
