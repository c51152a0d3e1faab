"""Operator logins: salted scrypt hashes in the config, sessions held in an HttpOnly cookie, CSRF tokens."""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
from dataclasses import dataclass, field

N, R, P = 2**14, 8, 1  # scrypt cost: ~50 ms per check on a Pi-class CPU, so guessing is slow
COOKIE = "rainbot_console"


def hash_password(password: str) -> str:
    salt = secrets.token_bytes(16)
    digest = hashlib.scrypt(password.encode(), salt=salt, n=N, r=R, p=P)
    return f"scrypt${N}${R}${P}${salt.hex()}${digest.hex()}"


def verify(password: str, stored: str) -> bool:
    try:
        _, n, r, p, salt, digest = stored.split("$")
        got = hashlib.scrypt(password.encode(), salt=bytes.fromhex(salt), n=int(n), r=int(r), p=int(p))
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(got.hex(), digest)


@dataclass
class Session:
    token: str
    csrf: str = field(default_factory=lambda: secrets.token_urlsafe(24))
    user: str | None = None  # an operator's name once logged in

    @property
    def role(self) -> str:
        return "operator" if self.user else "viewer"

    def csrf_ok(self, given: object) -> bool:
        return bool(given) and hmac.compare_digest(str(given), self.csrf)


class Sessions:
    """Every page gets a session (its CSRF token); a login makes it an operator's."""

    def __init__(self, operators: dict[str, str]) -> None:
        self.operators = operators
        self._unknown = hash_password(secrets.token_urlsafe(16))  # what an unknown name is checked against
        self._by_token: dict[str, Session] = {}
        self._lock = threading.Lock()

    def get_or_new(self, token: str | None) -> Session:
        """The page's session; a token this process does not know (it restarted) becomes a viewer's again."""
        with self._lock:
            if token and token in self._by_token:
                return self._by_token[token]
            s = Session(token if token and 20 <= len(token) <= 64 else secrets.token_urlsafe(32))
            self._by_token[s.token] = s
            return s

    def find(self, token: str | None) -> Session | None:
        with self._lock:
            return self._by_token.get(token or "")

    def login(self, session: Session, user: str, password: str) -> Session | None:
        """A new session (a new token: a token known before the login never becomes an operator's), or None."""
        stored = self.operators.get(user)
        # An unknown name costs the same one check, so timing does not tell which names exist.
        if not verify(password, stored or self._unknown) or stored is None:
            return None
        fresh = Session(secrets.token_urlsafe(32), user=user)
        with self._lock:
            self._by_token.pop(session.token, None)
            self._by_token[fresh.token] = fresh
        return fresh

    def logout(self, session: Session) -> None:
        session.user = None
