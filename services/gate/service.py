"""`rainbot-svc gate`: the operators' gate, between the console and the bench.

The console serves browsers; on a secured bench its bus credential may only stop, pause and ask this
gate (rainbot/secure.py). The gate holds the operators' hashes and its own bus credential that may send
exactly the verbs the console offers an operator. A page's login becomes a `login` here (the password
checked against the hash, throttled per name and per source: throttle.py) and returns a session token;
each operator action is an `act` carrying that token, refused unless the session is alive (not past
`session_s`, not idle past `idle_s`) and the verb is one the console offers. So a stolen console
credential can stop and pause the bench, as anyone may, and can do nothing else without an operator's
password.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Any, ClassVar

import zenoh
from pydantic import Field

from ...lab import Lab
from ...shared import messages as m
from ...shared.config import BenchConfig
from ...shared.errors import Refused
from ...shared.keys import NAME_PATTERN
from ...shared.roles import may_call
from ...shared.service import Context, Service, command
from .config import GateConfig
from .passwords import hash_password, verify
from .throttle import Throttle

log = logging.getLogger("rainbot.gate")

TOKEN_BYTES = 32


class Login(m.Args):
    user: str = Field(min_length=1, max_length=32)
    password: str = Field(min_length=1, max_length=256)
    source: str = Field("", max_length=64, description="where the console saw the login come from (its address)")


class Token(m.Args):
    token: str = Field(min_length=20, max_length=64)


NAME = NAME_PATTERN.strip("^$")


class Act(Token):
    cell: str | None = Field(None, pattern=NAME_PATTERN, description="another cell this gate serves")
    what: str = Field(pattern=f"^{NAME}/{NAME}$", description="service/verb, e.g. gantry/home")
    args: dict[str, Any] = Field(default_factory=dict)
    timeout_s: float = Field(30.0, gt=0, le=300)


@dataclass
class LoggedIn:
    user: str
    started: float
    used: float


class GateService(Service):
    name = "gate"
    actuator = False
    immediate_workers: ClassVar[int] = 4  # a long `act` (a move) must not hold up a login or a logout

    def __init__(self, config: BenchConfig, cells: list[str] | None = None) -> None:
        """`cells`: the other cells whose benches it acts on too ([]: any cell; None: its own only)."""
        super().__init__(config)
        self.cfg = GateConfig.of(config)
        self.cells: set[str] | None = None if cells == [] else {config.cell, *(cells or [])}
        self.throttle = Throttle(self.cfg.free_tries, self.cfg.first_wait_s, self.cfg.max_wait_s)
        self._logins: dict[str, LoggedIn] = {}
        self._lock = threading.Lock()
        self._unknown = hash_password(secrets.token_urlsafe(16))  # what an unknown name is checked against
        self.lab: Lab | None = None

    def on_bus(self, session: zenoh.Session) -> None:
        self.lab = Lab(self.config, session, own_session=False)

    def state_data(self) -> dict[str, Any]:
        with self._lock:
            return {"logged_in": len(self._logins), "cells": None if self.cells is None else sorted(self.cells)}

    # ----------------------------------------------------------------- sessions
    def _alive(self, token: str) -> LoggedIn:
        now = time.monotonic()
        with self._lock:
            s = self._logins.get(token)
            if s is not None and (now - s.started > self.cfg.session_s or now - s.used > self.cfg.idle_s):
                del self._logins[token]
                s = None
            if s is None:
                raise Refused("the login has ended (expired, idle too long, logged out, or the gate restarted): "
                              "log in again", code="not_logged_in")
            s.used = now
            return s

    @command("login", Login, motion=False)
    def login(self, args: Login, ctx: Context) -> dict[str, Any]:
        """Check an operator's password (throttled per name and per source); a session token on success."""
        keys = (f"user:{args.user}", *((f"source:{args.source}",) if args.source else ()))
        wait = self.throttle.wait_s(*keys)
        if wait > 0:
            ctx.emit("login", user=args.user, source=args.source, ok=False, why="throttled")
            raise Refused(f"too many failed logins: try again in {wait:.0f} s", code="throttled")
        stored = self.cfg.operators.get(args.user)
        # An unknown name costs the same one check, so timing does not tell which names exist.
        ok = verify(args.password, stored or self._unknown) and stored is not None
        ctx.emit("login", user=args.user, source=args.source, ok=ok)
        if not ok:
            self.throttle.failed(*keys)
            raise Refused("wrong name or password", code="login_refused")
        self.throttle.succeeded(*keys)
        token = secrets.token_urlsafe(TOKEN_BYTES)
        now = time.monotonic()
        with self._lock:
            self._logins[token] = LoggedIn(args.user, now, now)
        return {"token": token, "user": args.user, "session_s": self.cfg.session_s, "idle_s": self.cfg.idle_s}

    @command("logout", Token, motion=False)
    def logout(self, args: Token, ctx: Context) -> dict[str, Any]:
        with self._lock:
            self._logins.pop(args.token, None)
        return {"logged_in": False}

    @command("whoami", Token, motion=False)
    def whoami(self, args: Token, ctx: Context) -> dict[str, Any]:
        """The operator a live session belongs to (and it counts as use)."""
        return {"user": self._alive(args.token).user}

    @command("act", Act, motion=False)
    def act(self, args: Act, ctx: Context) -> dict[str, Any]:
        """One of the console's operator verbs, for the operator whose session `token` is."""
        who = self._alive(args.token)
        service, verb = args.what.split("/")
        if not may_call("gate", service, verb):  # the verbs the console offers an operator
            raise Refused(f"{args.what}: not a verb the console offers an operator", code="not_offered")
        cell = args.cell or self.config.cell
        if self.cells is not None and cell not in self.cells:
            raise Refused(f"cell: this gate does not serve cell {cell!r} (it serves {', '.join(sorted(self.cells))})",
                          code="not_served")
        assert self.lab is not None
        ok, error = True, None
        try:
            return self.lab.for_cell(cell).call(service, verb, timeout=args.timeout_s, **args.args)
        except Exception as exc:
            ok, error = False, str(exc)
            raise
        finally:
            ctx.emit("act", user=who.user, cell=cell, what=args.what, ok=ok, error=error)
