"""The dead-man: an actuator halts and latches, as for an e-stop, when whoever drives a run is lost.

The process driving a run (the engine, for a protocol or a campaign) holds a lease: it puts a `Lease` on
`<cell>/lease/<holder>` every ttl/4 while the run is active and `held: false` when it lets go. Every
actuator service watches the leases and its own router link:

* a held lease not renewed for its ttl (the driver was killed, hung, or its link cut) trips the dead-man;
* this service's router gone (Zenoh drops a link silent for the dead-man time) trips it while a lease is
  held or a motion command runs: the service stops motion and does not resume by itself.

A trip latches exactly as an e-stop does (only `reset` clears it) and the state says why. The link's return
changes nothing: the run, when its driver sees the latch, waits for an operator.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from . import messages as m
from .errors import RainbotError
from .identity import received
from .keys import Keys

CHECK_PERIOD_S = 0.02  # how late after the ttl a trip may come (besides a scheduling delay)

log = logging.getLogger("rainbot.deadman")


@dataclass
class _Held:
    lease: m.Lease
    renewed: float  # time.monotonic() of the last renewal


class LeaseHolder:
    """Holds `<cell>/lease/<holder>` for a run: renewed from its own thread until `release()`."""

    def __init__(self, session: zenoh.Session, keys: Keys, holder: str, run_id: str, ttl_s: float) -> None:
        self.session, self.key = session, keys.lease(holder)
        self.lease = m.Lease(holder=holder, run_id=run_id, ttl_s=ttl_s)
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._renew, name=f"lease-{holder}", daemon=True)
        self._thread.start()

    def _put(self, lease: m.Lease) -> None:
        try:
            self.session.put(self.key, m.encode(lease.model_copy(update={"ts": m.utcnow()})), encoding=m.MSGPACK)
        except Exception:  # the session is closing; the watchers' ttl does the rest
            log.warning("lease %s: put failed", self.key)

    def _renew(self) -> None:
        while True:
            self._put(self.lease)
            if self._done.wait(self.lease.ttl_s / 4):
                return

    def release(self) -> None:
        """Let go cleanly (the run ended, or its process stops on purpose): no watcher trips."""
        if self._done.is_set():
            return
        self._done.set()
        self._thread.join(timeout=2)
        self._put(self.lease.model_copy(update={"held": False}))


class Deadman:
    """An actuator service's watch: calls `trip(why)` once per loss (see the module's docstring)."""

    def __init__(self, session: zenoh.Session, keys: Keys, *, via_router: bool, busy: Callable[[], bool],
                 trip: Callable[[str], None], stop: threading.Event) -> None:
        self.session, self.via_router, self.busy, self.trip, self._stop = session, via_router, busy, trip, stop
        self._held: dict[str, _Held] = {}
        self._lock = threading.Lock()
        self.router_lost_at: float | None = None
        self._sub = session.declare_subscriber(keys.all_leases, self._on_lease)
        self._thread = threading.Thread(target=self._watch, name="deadman", daemon=True)
        self._thread.start()

    def undeclare(self) -> None:
        self._sub.undeclare()

    def _on_lease(self, sample: zenoh.Sample) -> None:
        try:
            got = received(sample.key_expr, sample.payload.to_bytes(), m.Lease, str(sample.encoding))
        except RainbotError as exc:  # not a lease: ignored, and said once in the log
            log.warning("ignored a bad lease on %s: %s", sample.key_expr, exc)
            return
        if got is None:  # a lease naming another holder than its key's: never lets go of anyone's
            return
        lease = got[1]
        with self._lock:
            if lease.held:
                self._held[lease.holder] = _Held(lease, time.monotonic())
            else:
                self._held.pop(lease.holder, None)

    def _expired(self, now: float) -> list[_Held]:
        with self._lock:
            gone = [h for h in self._held.values() if now - h.renewed > h.lease.ttl_s]
            for h in gone:  # one trip per loss; a driver that comes back holds a fresh lease
                del self._held[h.lease.holder]
        return gone

    def _watch(self) -> None:
        while not self._stop.wait(CHECK_PERIOD_S):
            now = time.monotonic()
            for h in self._expired(now):
                self.trip(f"dead-man: the run's driver ({h.lease.holder}, run {h.lease.run_id}) went silent for "
                          f"{now - h.renewed:.2f} s (limit {h.lease.ttl_s:g} s)")
            if self.via_router:
                self._check_router(now)

    def _check_router(self, now: float) -> None:
        if list(self.session.info.routers_zid()):
            self.router_lost_at = None
            return
        if self.router_lost_at is not None:
            return
        self.router_lost_at = now
        with self._lock:
            driven = bool(self._held)
            self._held.clear()
        if driven or self.busy():
            self.trip("dead-man: lost the router (no message for the dead-man time) during "
                      + ("a run" if driven else "a motion command"))
