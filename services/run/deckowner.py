"""The cell's tracked deck, owned by the run service alone: loaded from the deck file and the deck-state file,
saved on every change (its one writer), put on `<cell>/run/deck` after each change and given to anyone who asks
that key. Everyone else holds a view that refuses changes (shared/deck.py's freeze).
"""

from __future__ import annotations

from typing import Any

import zenoh

from ...shared import messages as m
from ...shared.config import BenchConfig
from ...shared.deck import Deck, DeckState
from ...shared.keys import Keys
from ..gantry.config import bench_deck


class DeckOwner:
    def __init__(self, config: BenchConfig) -> None:
        self.config = config
        self.keys = Keys(config.cell)
        self.session: zenoh.Session | None = None
        self.deck = self._load()

    def _load(self) -> Deck:
        deck = bench_deck(self.config, owner=True)
        deck.watchers.append(lambda _deck: self.publish())
        return deck

    def declare(self, session: zenoh.Session) -> list[Any]:
        """The deck's key: answered to a get (the deck as it is now), and put after every change."""
        self.session = session
        return [session.declare_queryable(self.keys.deck(), self._on_query)]

    def message(self) -> m.DeckSnapshot:
        snap = self.deck.snapshot()
        return m.DeckSnapshot(used=snap["used"], contents=snap["contents"],
                              spec=self.deck.spec.model_dump(mode="json"))

    def publish(self) -> None:
        if self.session is not None:
            self.session.put(self.keys.deck(), m.encode(self.message()), encoding=m.MSGPACK)

    def _on_query(self, query: zenoh.Query) -> None:
        raw = query.payload.to_bytes() if query.payload is not None else b""
        enc = m.payload_encoding(raw, query.encoding)
        query.reply(self.keys.deck(), m.encode(self.message(), enc), encoding=enc)

    # ----------------------------------------------------------------- what a person did (the run service's verbs)
    def refill(self, rack: str | None) -> int:
        return self.deck.refill_tips(rack)

    def reset(self) -> None:
        """Every rack full, every well as the deck file says: the tracking starts again."""
        DeckState(self.config.path(self.config.deck_state)).clear()
        self.deck = self._load()
        self.publish()

    def reload(self) -> Deck:
        """The deck file read again (labware moved in it), the tracked tips and contents kept."""
        self.deck = self._load()
        self.publish()
        return self.deck
