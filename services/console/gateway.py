"""`rainbot-svc console`: the browser console's gateway. One Zenoh session (this service's), one page, one
WebSocket. The bus side keeps a snapshot of every service (states, liveliness, last events), the pending
proposal and the campaign's values, and pushes each change to every page; the page's actions become the
same bus verbs the CLI sends. The e-stop has executors of its own, so it never waits behind a command.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import ssl
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from importlib import resources
from typing import Any, Literal

import zenoh
from aiohttp import WSMsgType, web
from pydantic import Field, ValidationError

from ...lab import EStopResult, Lab, confirmed
from ...lab.engine import LIVE
from ...lab.plans.campaign.approval import parse_candidate
from ...shared import messages as m
from ...shared.config import BenchConfig
from ...shared.errors import BadInput, RainbotError, Refused, from_validation
from ...shared.identity import M, received
from ...shared.keys import NAME_PATTERN
from ...shared.registry import is_actuator
from ...shared.service import Service
from .auth import COOKIE, Session, Sessions
from .config import ConsoleConfig
from .edge import Edge
from .fleet import FleetView

OBSERVATIONS_KEPT = 500
HEARTBEAT_S = 1.0
UNSHOWN = ("user", "source")  # an event's fields the page never shows: operators are named to nobody there


# ----------------------------------------------------------------- what a page may send
class OnCell(m.Args):
    cell: str | None = Field(None, pattern=NAME_PATTERN)  # a fleet's panel: that cell (default: the console's own)


class Reset(OnCell):
    service: str = Field(min_length=1, max_length=64)


class RunVerb(OnCell):
    verb: Literal["pause", "resume", "abort"]


class QueueVerb(OnCell):
    """A queued run started next (the queue let run again) or taken out of the queue."""

    verb: Literal["start", "remove"]
    item: str = Field(pattern=r"^[0-9a-f]{1,64}$")


class Decide(m.Args):
    version: int = Field(ge=0)


class EditCandidate(Decide):
    index: int = Field(ge=0, le=47)
    candidate: str = Field(min_length=1, max_length=200)  # as typed: "4,3,4,2"


class ToWell(m.Args):
    labware: str = Field(min_length=1, max_length=64)
    well: str = Field("A1", min_length=2, max_length=3)


class DoctorAnswer(m.Args):
    key: str = Field(min_length=1, max_length=80)  # the bring-up's question (rainbot/doctor/desk.py)
    answer: str = Field(min_length=1, max_length=64)


class NoArgs(m.Args):
    pass


# type -> (who may, argument model). Pausing is a stop, so anyone may; the rest needs an operator.
ACTIONS: dict[str, tuple[str, type[m.Args]]] = {
    "estop": ("viewer", NoArgs), "reset": ("operator", Reset), "run": ("operator", RunVerb),
    "queue": ("operator", QueueVerb),
    "pause": ("viewer", OnCell), "approve": ("operator", Decide), "reject": ("operator", Decide),
    "edit": ("operator", EditCandidate), "home": ("operator", NoArgs), "to_well": ("operator", ToWell),
    "doctor": ("operator", DoctorAnswer),
}


class ConsoleService(Service):
    name = "console"
    actuator = False

    def __init__(self, config: BenchConfig, bind: str | None = None, port: int | None = None,
                 cells: list[str] | None = None) -> None:
        super().__init__(config)
        # A fleet's console (cells: those named, or [] for every cell): a panel per cell, and its E-STOP
        # stops every cell on the network.
        self.fleet = FleetView(cells, self._push) if cells is not None else None
        cc = ConsoleConfig.of(config)
        self.cc = cc.model_copy(update={k: v for k, v in (("bind", bind), ("port", port)) if v is not None})
        self.sessions = Sessions()
        self.snapshot: dict[str, Any] = {"services": {}, "observations": [], "estop": None, "cell": config.cell}
        self._snap_lock = threading.Lock()
        self._estop_pool = ThreadPoolExecutor(2, thread_name_prefix="console-estop")
        self._cmd_pool = ThreadPoolExecutor(4, thread_name_prefix="console-cmd")
        self._clients: dict[web.WebSocketResponse, Session] = {}  # every open page
        self._tasks: set[asyncio.Future[Any]] = set()
        self.loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self._startup_error: BaseException | None = None
        self.lab: Lab | None = None
        tls = bool(self.cc.tls_cert and self.cc.tls_key)
        host = "127.0.0.1" if self.cc.bind in ("0.0.0.0", "::") else self.cc.bind
        self.url = f"{'https' if tls else 'http'}://{host}:{self.cc.port}/"
        self.edge = Edge(self.url, self.cc.public_urls, tls)

    # ----------------------------------------------------------------- lifecycle
    def open(self) -> None:
        threading.Thread(target=self._serve, name="console-http", daemon=True).start()
        if not self._ready.wait(20) or self._startup_error is not None:
            raise RainbotError(f"the console could not listen on {self.cc.bind}:{self.cc.port}: "
                               f"{self._startup_error}", code="serve")

    def on_bus(self, s: zenoh.Session) -> None:
        self.lab = Lab(self.config, s, own_session=False)
        self._declared.append(s.declare_subscriber(self.keys.all_states, self._on_state))
        self._declared.append(s.declare_subscriber(self.keys.all_events, self._on_event))
        self._declared.append(s.declare_subscriber(self.keys.observation(), self._on_observation))
        self._declared.append(s.liveliness().declare_subscriber(self.keys.all_alive, self._on_alive, history=True))
        if self.fleet is not None:
            self._declared.extend(self.fleet.declare(s))
        for name in self.config.services:  # declared: shown lost until it is up (a stopped actuator is news)
            self._set_service(name, alive=False)
        for name, st in self.lab.status().items():  # what is up already, before the first change
            self._set_service(name, alive=True, state=st)

    def start(self) -> None:
        super().start()
        print(f"console: open {self.url}", flush=True)

    def close(self) -> None:
        if self.loop is not None and self.loop.is_running():
            self.loop.call_soon_threadsafe(self.loop.stop)
        self._estop_pool.shutdown(wait=False, cancel_futures=True)
        self._cmd_pool.shutdown(wait=False, cancel_futures=True)

    def state_data(self) -> dict[str, Any]:
        return {"url": self.url, "pages": len(self._clients)}

    # ----------------------------------------------------------------- the bus side (Zenoh threads)
    def _set_service(self, name: str, alive: bool | None = None, state: m.State | None = None,
                     event: dict[str, Any] | None = None) -> None:
        with self._snap_lock:
            entry = self.snapshot["services"].setdefault(name, {"name": name, "alive": False, "actuator":
                                                                is_actuator(name), "last_event": None})
            if alive is not None:
                entry["alive"] = alive
            if state is not None:
                entry.update(estopped=state.estopped, busy=state.busy, fault=state.fault,
                             latched_why=state.latched_why, data=state.data, ts=state.ts)
            if event is not None:
                entry["last_event"] = event
            value = dict(entry)
        because = "state" if state is not None else "event" if event is not None else "alive"
        self._push({"type": "service", "value": value, "because": because})

    def _on_state(self, sample: zenoh.Sample) -> None:
        got = self._received(sample, m.State)
        if got is not None:
            self._set_service(got[0], state=got[1])

    def _on_event(self, sample: zenoh.Sample) -> None:
        got = self._received(sample, m.Event)
        if got is not None:
            name, ev = got
            shown = {k: v for k, v in ev.data.items() if k not in UNSHOWN}  # who did it: the bus's, not the page's
            self._set_service(name, event={"kind": ev.kind, "op": ev.op, "ts": ev.ts,
                                           "data": json.dumps(shown, default=str)[:200]})

    def _received(self, sample: zenoh.Sample, model: type[M]) -> tuple[str, M] | None:
        """A sample of this cell as its sender's message, the sender named by its key (shared/identity.py)."""
        try:
            got = received(sample.key_expr, sample.payload.to_bytes(), model, str(sample.encoding))
        except RainbotError:
            return None
        if got is None or got[0].cell != self.config.cell:
            return None
        return got[0].service, got[1]

    def _on_observation(self, sample: zenoh.Sample) -> None:
        try:
            ob = m.decode(sample.payload.to_bytes(), m.Observation, str(sample.encoding))
        except RainbotError:
            return
        value = {"trial": ob.trial, "value": ob.value, "best": ob.best, "candidate": ob.candidate}
        with self._snap_lock:
            self.snapshot["observations"] = [*self.snapshot["observations"], value][-OBSERVATIONS_KEPT:]
        self._push({"type": "observation", "value": value})

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            name = self.keys.service_of(str(sample.key_expr))
        except ValueError:
            return
        self._set_service(name, alive=sample.kind != zenoh.SampleKind.DELETE)

    def _push(self, msg: dict[str, Any]) -> None:
        loop = self.loop
        if loop is not None and loop.is_running():
            loop.call_soon_threadsafe(self._broadcast, json.dumps(msg, default=str))

    def _broadcast(self, text: str) -> None:
        for ws in list(self._clients):
            if not ws.closed:
                self._spawn(ws.send_str(text))

    def _spawn(self, coro: Any) -> None:
        """A task kept until done (the loop holds only weak references to tasks)."""
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # ----------------------------------------------------------------- actions (worker threads)
    def _estop(self) -> dict[str, Any]:
        """The fan-out get on estop/** (a fleet's: every cell's), repeated until every one that could still
        confirm did or estop_retry_s passed; judged as the CLI judges it (EStopResult.ok, `confirmed`). Names
        are `cell/service` in a fleet."""
        assert self.lab is not None
        t0 = time.perf_counter()
        got: dict[str, EStopResult] = {}
        while True:
            results = self.lab.estop_all_cells(timeout=0.5) if self.fleet else {self.config.cell: self.lab.estop(0.5)}
            for cell, res in results.items():
                got[cell] = got[cell].merged(res) if cell in got else res
            if not any(r.waiting for r in got.values()) or time.perf_counter() - t0 > self.cc.estop_retry_s:
                break
        acks: dict[str, Any] = {}
        unconfirmed: list[str] = []
        down: dict[str, str] = {}
        for cell, res in sorted(got.items()):
            name = (lambda n, c=cell: f"{c}/{n}") if self.fleet else (lambda n: n)
            acks.update({name(n): {"latched": a.latched, "halt_ms": a.halt_ms, "ms": round(res.latency_ms[n], 2)}
                         for n, a in res.acks.items()})
            unconfirmed += [name(n) for n in sorted(res.waiting)]
            down.update({name(n): why for n, why in res.down.items()})
        out = {"acks": acks, "unconfirmed": unconfirmed, "down": down, "ok": confirmed(got),
               "ms": round((time.perf_counter() - t0) * 1000, 2), "at": time.time()}
        with self._snap_lock:
            self.snapshot["estop"] = out
        self._push({"type": "estop", "value": out})
        return out

    def _idle(self) -> None:
        run = self.snapshot["services"].get("run")
        if run and run.get("alive") and (run.get("data") or {}).get("state") in LIVE:
            raise Refused("a run is live: pause or abort it before moving by hand", code="run_live")

    def _act(self, kind: str, args: Any, session: Session) -> dict[str, Any]:
        lab = self.lab
        assert lab is not None
        if kind == "estop":
            return self._estop()
        if kind == "pause":  # a stop: anyone may, with the console's own credential
            return (lab.for_cell(args.cell) if args.cell else lab).call("run", "pause", timeout=10)
        if kind == "reset":
            return self._operator(session, args.service, "reset", cell=args.cell, timeout=60)
        if kind == "run":
            return self._operator(session, "run", args.verb, cell=args.cell, timeout=10)
        if kind == "queue":
            return self._operator(session, "run", args.verb, cell=args.cell, timeout=10, item=args.item)
        if kind in ("approve", "reject"):
            return self._operator(session, "ceid", kind, version=args.version)
        if kind == "edit":
            return self._operator(session, "ceid", "edit", version=args.version, index=args.index,
                                  candidate=parse_candidate(args.candidate))
        if kind == "doctor":  # the bring-up's question answered (what it moves, it has said before it asks)
            return self._operator(session, "doctor", "answer", key=args.key, answer=args.answer)
        self._idle()
        if kind == "home":
            return self._operator(session, "gantry", "home", timeout=120)
        return self._operator(session, "gantry", "to_well", labware=args.labware, well=args.well, where="above",
                              timeout=120)

    def _operator(self, session: Session, service: str, verb: str, cell: str | None = None, timeout: float = 10,
                  **args: Any) -> dict[str, Any]:
        """An operator's verb, asked of the gate with the operator's session there (services/gate): the
        console's own credential may not command anything itself."""
        assert self.lab is not None
        try:
            return self.lab.call("gate", "act", timeout=timeout + 5, token=session.gate_token, cell=cell,
                                 what=f"{service}/{verb}", args=args, timeout_s=timeout)
        except Refused as exc:
            if exc.code == "not_logged_in":  # the gate ended it: so does the page
                self.sessions.logout(session)
            raise

    async def _dispatch(self, session: Session, raw: str) -> dict[str, Any]:
        """One message from a page: validated, allowed, then done; every outcome is a reply, never a drop."""
        if len(raw) > self.cc.max_frame:
            raise BadInput(f"message: {len(raw)} bytes is more than the console takes ({self.cc.max_frame})",
                           field="message")
        try:
            msg = json.loads(raw)
        except ValueError:
            raise BadInput("message: not JSON", field="message") from None
        if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
            raise BadInput("message: must be an object with a 'type'", field="type")
        kind = msg["type"]
        if kind not in ACTIONS:
            raise BadInput(f"type: unknown message type {kind!r} (one of {', '.join(sorted(ACTIONS))})", field="type")
        role, model = ACTIONS[kind]
        if role == "operator" and (session.role != "operator" or self.sessions.find(session.token) is not session):
            raise Refused(f"{kind}: needs an operator login", code="not_operator")
        try:
            args = model.model_validate({k: v for k, v in msg.items() if k not in ("type", "id")})
        except ValidationError as exc:
            raise from_validation(exc) from None
        assert self.loop is not None
        pool = self._estop_pool if kind == "estop" else self._cmd_pool
        ok, error = True, None
        try:
            return await self.loop.run_in_executor(pool, self._act, kind, args, session)
        except RainbotError as exc:
            ok, error = False, exc.message
            raise
        finally:  # who did what, on the bus (the twin's log keeps it)
            self.emit("operator", {"user": session.user or "viewer", "action": kind,
                                   "args": args.model_dump(), "ok": ok, "error": error})

    # ----------------------------------------------------------------- HTTP and the WebSocket (its loop)
    def _serve(self) -> None:
        try:
            self.loop = asyncio.new_event_loop()
            asyncio.set_event_loop(self.loop)
            app = web.Application(client_max_size=64 * 1024, middlewares=[self._guard])
            app.add_routes([web.get("/", self._page), web.get("/ws", self._ws), web.post("/login", self._login),
                            web.post("/logout", self._logout), web.post("/api/estop", self._post_estop),
                            web.get("/api/state", self._state), web.get("/static/{name}", self._static)])
            runner = web.AppRunner(app, access_log=None)
            self.loop.run_until_complete(runner.setup())
            ctx = None
            if self.cc.tls_cert and self.cc.tls_key:
                ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
                ctx.load_cert_chain(self.config.path(self.cc.tls_cert), self.config.path(self.cc.tls_key))
            site = web.TCPSite(runner, self.cc.bind, self.cc.port, ssl_context=ctx)
            self.loop.run_until_complete(site.start())
            self.loop.create_task(self._heartbeat())
        except BaseException as exc:  # a port in use, a bad certificate: start() says so
            self._startup_error = exc
            self._ready.set()
            return
        self._ready.set()
        self.loop.run_forever()
        self.loop.run_until_complete(runner.cleanup())

    @web.middleware
    async def _guard(self, request: web.Request, handler: Any) -> web.StreamResponse:
        """Every request: its Host one this console is opened at (edge.py), and the headers every answer carries."""
        if not self.edge.host_ok(request.headers.get("Host")):
            return web.Response(status=421, text="this console answers only at its own addresses "
                                "([console] public_urls)", headers=self.edge.headers())
        try:
            resp = await handler(request)
        except web.HTTPException as exc:
            exc.headers.update(self.edge.headers())
            raise
        if not resp.prepared:  # a WebSocket's answer went out with its upgrade
            resp.headers.update(self.edge.headers())
        return resp

    async def _heartbeat(self) -> None:
        while True:
            self._broadcast(json.dumps({"type": "hb", "t": time.time()}))
            await asyncio.sleep(HEARTBEAT_S)

    def _session(self, request: web.Request) -> Session:
        return self.sessions.get_or_new(request.cookies.get(COOKIE))

    def _with_cookie(self, resp: web.StreamResponse, s: Session) -> web.StreamResponse:
        resp.set_cookie(COOKIE, s.token, httponly=True, samesite="Strict", secure=bool(self.cc.tls_cert))
        return resp

    def _browser_origin_ok(self, request: web.Request) -> bool:
        """No Origin (a client that is not a browser), or one of the console's own."""
        origin = request.headers.get("Origin")
        return origin is None or self.edge.origin_ok(origin)

    async def _page(self, request: web.Request) -> web.StreamResponse:
        s = self._session(request)
        mode = "login" if self.cc.view_login and s.role != "operator" else "console"
        html = (resources.files(__package__) / "static" / "index.html").read_text()
        for key, value in (("csrf", s.csrf), ("role", s.role), ("user", s.user or ""), ("mode", mode)):
            html = html.replace("{{" + key + "}}", value)
        with self._snap_lock:
            twin = self.snapshot["services"].get("twin") or {}
        url = (twin.get("data") or {}).get("url") if twin.get("alive") else None
        resp = web.Response(text=html, content_type="text/html", headers=self.edge.page_headers(url))
        return self._with_cookie(resp, s)

    async def _static(self, request: web.Request) -> web.StreamResponse:
        name = request.match_info["name"]
        if name not in ("console.js", "console.css"):
            raise web.HTTPNotFound()
        body = (resources.files(__package__) / "static" / name).read_bytes()
        return web.Response(body=body, content_type="text/javascript" if name.endswith(".js") else "text/css")

    def _form_checked(self, s: Session, request: web.Request, form: Any) -> None:
        if not self._browser_origin_ok(request):
            raise web.HTTPForbidden(text="a form from another site is refused")
        if not s.csrf_ok(form.get("csrf")):
            raise web.HTTPForbidden(text="missing or wrong CSRF token: reload the page")

    async def _login(self, request: web.Request) -> web.StreamResponse:
        """The operator's name and password go to the gate (services/gate), which checks and throttles."""
        s = self._session(request)
        form = await request.post()
        self._form_checked(s, request, form)
        user, password = str(form.get("user", ""))[:32], str(form.get("password", ""))[:256]
        assert self.loop is not None and self.lab is not None
        try:
            got = await self.loop.run_in_executor(self._cmd_pool, lambda: self.lab.call(
                "gate", "login", timeout=10, user=user or "?", password=password or "?", source=request.remote or ""))
        except RainbotError as exc:
            why = "throttled" if exc.code == "throttled" else "failed" if exc.code == "login_refused" else "gate"
            self.emit("operator", {"user": user, "action": "login", "ok": False, "error": exc.message})
            raise web.HTTPSeeOther(f"/?login={why}") from None
        fresh = self.sessions.logged_in(s, got["user"], got["token"], got["session_s"], got["idle_s"])
        self.emit("operator", {"user": got["user"], "action": "login", "ok": True, "error": None})
        raise self._with_cookie(web.HTTPSeeOther("/"), fresh)  # type: ignore[misc]

    async def _logout(self, request: web.Request) -> web.StreamResponse:
        s = self._session(request)
        form = await request.post()
        self._form_checked(s, request, form)
        token = s.gate_token
        self.sessions.logout(s)
        if token and self.lab is not None and self.loop is not None:
            lab = self.lab
            with contextlib.suppress(RainbotError):
                await self.loop.run_in_executor(self._cmd_pool, lambda: lab.call("gate", "logout", timeout=5,
                                                                                  token=token))
        raise web.HTTPSeeOther("/")

    async def _post_estop(self, request: web.Request) -> web.StreamResponse:
        """The page's fallback when its WebSocket is down. A stop is not refused for a token a restarted
        gateway forgot: a browser's Origin naming this console (other sites cannot forge it) passes too. A
        request with neither (another site's page, a script) is refused: a stop is also a way to stop
        someone's experiment. No login is ever asked."""
        s = self.sessions.get_or_new(request.cookies.get(COOKIE))
        if not (self.edge.origin_ok(request.headers.get("Origin")) or s.csrf_ok(request.headers.get("X-CSRF-Token"))):
            raise web.HTTPForbidden(text="an e-stop POST needs this console's page (its origin or CSRF token)")
        return web.json_response({"ok": True, "result": await self._dispatch(s, '{"type": "estop"}')})

    async def _state(self, request: web.Request) -> web.StreamResponse:
        s = self.sessions.find(request.cookies.get(COOKIE))
        if self.cc.view_login and (s is None or s.role != "operator"):
            raise web.HTTPUnauthorized(text="log in to view")
        with self._snap_lock:
            return web.json_response(self._snapshot(), dumps=lambda o: json.dumps(o, default=str))

    def _snapshot(self) -> dict[str, Any]:
        """What a page starts from: this cell's services and campaign, and a fleet's cells."""
        return {**self.snapshot, "fleet": self.fleet.snapshot() if self.fleet else None}

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        # A browser names the page's origin; it must be one of this console's (clients without a browser send none).
        if not self._browser_origin_ok(request):
            raise web.HTTPForbidden(text="WebSocket from another origin refused")
        s = self.sessions.get_or_new(request.cookies.get(COOKIE)) if request.cookies.get(COOKIE) else None
        if s is None or (self.cc.view_login and s.role != "operator"):
            raise web.HTTPUnauthorized(text="open the console's page first")
        ws = web.WebSocketResponse(max_msg_size=1 << 20, heartbeat=None)  # our limit is max_frame: see _dispatch
        await ws.prepare(request)
        with self._snap_lock:
            snap = json.dumps({"type": "snapshot", "value": self._snapshot(), "user": s.user, "role": s.role,
                               "csrf": s.csrf}, default=str)
        await ws.send_str(snap)
        self._clients[ws] = s
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    await ws.send_str(json.dumps({"type": "error", "message": "message: must be JSON text",
                                                  "field": "message"}))
                    continue
                self._spawn(self._answer(ws, s, msg.data))
        finally:
            self._clients.pop(ws, None)
        return ws

    async def _answer(self, ws: web.WebSocketResponse, s: Session, raw: str) -> None:
        try:
            msg_id = json.loads(raw).get("id") if len(raw) <= self.cc.max_frame else None
        except (ValueError, AttributeError):
            msg_id = None
        try:
            result = await self._dispatch(s, raw)
            reply = {"type": "result", "id": msg_id, "ok": True, "result": result}
        except RainbotError as exc:
            reply = {"type": "error", "id": msg_id, "ok": False, "kind": exc.kind, "code": exc.code,
                     "message": exc.message, "field": exc.field}
        if not ws.closed:
            await ws.send_str(json.dumps(reply, default=str))
