"""The console's browser sessions: an HttpOnly cookie each, a CSRF token each, and, for an operator, the
gate's session token (the gate checks passwords and holds the operators' hashes: services/gate).

A session ends when its login does (the gate's `session_s` and `idle_s`, mirrored here), or after
`viewer_s` unused; at most `KEPT` are remembered, the least recently used forgotten first, so pages
opened by the thousand cost bounded memory.
"""

from __future__ import annotations

import hmac
import secrets
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

COOKIE = "rainbot_console"
KEPT = 10_000
VIEWER_S = 12 * 3600.0


@dataclass
class Session:
    token: str
    csrf: str = field(default_factory=lambda: secrets.token_urlsafe(24))
    user: str | None = None  # an operator's name once logged in
    gate_token: str | None = None  # the gate's session for that operator
    started: float = field(default_factory=time.monotonic)
    used: float = field(default_factory=time.monotonic)
    session_s: float = VIEWER_S
    idle_s: float = VIEWER_S

    @property
    def role(self) -> str:
        return "operator" if self.user else "viewer"

    def csrf_ok(self, given: object) -> bool:
        return bool(given) and hmac.compare_digest(str(given), self.csrf)

    def ended(self, now: float) -> bool:
        return now - self.started > self.session_s or now - self.used > self.idle_s


class Sessions:
    """Every page gets a session (its CSRF token); a login through the gate makes a new one an operator's."""

    def __init__(self) -> None:
        self._by_token: OrderedDict[str, Session] = OrderedDict()
        self._lock = threading.Lock()

    def _live(self, token: str | None, now: float) -> Session | None:
        s = self._by_token.get(token or "")
        if s is None:
            return None
        if s.ended(now):
            del self._by_token[s.token]
            return None
        s.used = now
        self._by_token.move_to_end(s.token)
        return s

    def _keep(self, s: Session) -> Session:
        self._by_token[s.token] = s
        while len(self._by_token) > KEPT:
            self._by_token.popitem(last=False)
        return s

    def get_or_new(self, token: str | None) -> Session:
        """The page's session; one this process does not know (it restarted) or that ended is a viewer's
        again, under the same token so an open page keeps working (a login always makes a new token)."""
        with self._lock:
            s = self._live(token, time.monotonic())
            if s is None:
                s = self._keep(Session(token if token and 20 <= len(token) <= 64 else secrets.token_urlsafe(32)))
            return s

    def find(self, token: str | None) -> Session | None:
        with self._lock:
            return self._live(token, time.monotonic())

    def logged_in(self, old: Session, user: str, gate_token: str, session_s: float, idle_s: float) -> Session:
        """A new session for the operator the gate let in; the page's old one is forgotten."""
        fresh = Session(secrets.token_urlsafe(32), user=user, gate_token=gate_token, session_s=session_s,
                        idle_s=idle_s)
        with self._lock:
            self._by_token.pop(old.token, None)
            return self._keep(fresh)

    def logout(self, session: Session) -> None:
        with self._lock:
            self._by_token.pop(session.token, None)
        session.user = session.gate_token = None
