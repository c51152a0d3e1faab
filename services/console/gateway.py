"""`rainbot-svc console`: the browser console's gateway. One Zenoh session (this service's), one page, one
WebSocket. The bus side keeps a snapshot of every service (states, liveliness, last events), the pending
proposal and the campaign's values, and pushes each change to every page; the page's actions become the
same bus verbs the CLI sends. The e-stop has executors of its own, so it never waits behind a command.
"""

from __future__ import annotations

import asyncio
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

from ...lab import Lab
from ...shared import messages as m
from ...shared.config import BenchConfig
from ...shared.errors import BadInput, RainbotError, Refused, from_validation
from ...shared.keys import NAME_PATTERN
from ...shared.registry import is_actuator
from ...shared.service import Service
from ..ceid.cli import parse_candidate
from .auth import COOKIE, Session, Sessions
from .config import ConsoleConfig
from .fleet import FleetView

OBSERVATIONS_KEPT = 500
HEARTBEAT_S = 1.0
LIVE_RUN = ("starting", "running", "paused", "waiting", "resuming")


# ----------------------------------------------------------------- what a page may send
class OnCell(m.Args):
    cell: str | None = Field(None, pattern=NAME_PATTERN)  # a fleet's panel: that cell (default: the console's own)


class Reset(OnCell):
    service: str = Field(min_length=1, max_length=64)


class RunVerb(OnCell):
    verb: Literal["pause", "resume", "abort"]


class Decide(m.Args):
    version: int = Field(ge=0)


class EditCandidate(Decide):
    index: int = Field(ge=0, le=47)
    candidate: str = Field(min_length=1, max_length=200)  # as typed: "4,3,4,2"


class ToWell(m.Args):
    labware: str = Field(min_length=1, max_length=64)
    well: str = Field("A1", min_length=2, max_length=3)


class NoArgs(m.Args):
    pass


# type -> (who may, argument model). Pausing is a stop, so anyone may; the rest needs an operator.
ACTIONS: dict[str, tuple[str, type[m.Args]]] = {
    "estop": ("viewer", NoArgs), "reset": ("operator", Reset), "run": ("operator", RunVerb),
    "pause": ("viewer", OnCell), "approve": ("operator", Decide), "reject": ("operator", Decide),
    "edit": ("operator", EditCandidate), "home": ("operator", NoArgs), "to_well": ("operator", ToWell),
}


def _own_origin(request: web.Request) -> str:
    """The origin the page was served from, as a browser names it in Origin."""
    return f"{request.scheme}://{request.host}"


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
        self.sessions = Sessions(self.cc.operators)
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
        tls = self.cc.tls_cert and self.cc.tls_key
        host = "127.0.0.1" if self.cc.bind in ("0.0.0.0", "::") else self.cc.bind
        self.url = f"{'https' if tls else 'http'}://{host}:{self.cc.port}/"

    # ----------------------------------------------------------------- lifecycle
    def open(self) -> None:
        threading.Thread(target=self._serve, name="console-http", daemon=True).start()
        if not self._ready.wait(20) or self._startup_error is not None:
            raise RainbotError(f"the console could not listen on {self.cc.bind}:{self.cc.port}: "
                               f"{self._startup_error}", code="serve")

    def start(self) -> None:
        super().start()
        assert self.session is not None
        self.lab = Lab(self.config, self.session, own_session=False)
        s = self.session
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
        print(f"console: open {self.url}", flush=True)

    def close(self) -> None:
        if self.loop is not None and self.loop.is_running():
            self.loop.call_soon_threadsafe(self.loop.stop)
        self._estop_pool.shutdown(wait=False, cancel_futures=True)
        self._cmd_pool.shutdown(wait=False, cancel_futures=True)

    def state_data(self) -> dict[str, Any]:
        return {"url": self.url, "pages": len(self._clients), "operators": sorted(self.cc.operators)}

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
        try:
            st = m.decode(sample.payload.to_bytes(), m.State, str(sample.encoding))
        except RainbotError:
            return
        self._set_service(st.service, state=st)

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            ev = m.decode(sample.payload.to_bytes(), m.Event, str(sample.encoding))
        except RainbotError:
            return
        self._set_service(ev.service, event={"kind": ev.kind, "op": ev.op, "ts": ev.ts,
                                             "data": json.dumps(ev.data, default=str)[:200]})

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
    def _estop_round(self) -> tuple[dict[str, Any], set[str], dict[str, str]]:
        """One fan-out e-stop (a fleet's: every cell's): acks, actuators that had to latch, those down; named
        `cell/service` in a fleet."""
        assert self.lab is not None
        results = self.lab.estop_all_cells(timeout=0.5) if self.fleet else {self.config.cell: self.lab.estop(0.5)}
        acks: dict[str, Any] = {}
        actuators: set[str] = set()
        down: dict[str, str] = {}
        for cell, res in results.items():
            name = (lambda n, c=cell: f"{c}/{n}") if self.fleet else (lambda n: n)
            acks.update({name(n): {"latched": a.latched, "halt_ms": a.halt_ms, "ms": round(res.latency_ms[n], 2)}
                         for n, a in res.acks.items()})
            actuators |= {name(n) for n in res.actuators}
            down.update({name(n): why for n, why in res.down.items()})
        return acks, actuators, down

    def _estop(self) -> dict[str, Any]:
        """The fan-out get on estop/**, repeated until every live actuator acked or estop_retry_s passed."""
        t0 = time.perf_counter()
        acks: dict[str, dict[str, Any]] = {}
        while True:
            new, actuators, down = self._estop_round()
            acks.update(new)
            waiting = {n for n in actuators if not acks.get(n, {}).get("latched")} - set(down)
            if not waiting or time.perf_counter() - t0 > self.cc.estop_retry_s:
                break
        out = {"acks": acks, "unconfirmed": sorted(waiting), "down": down, "ok": not waiting and not down,
               "ms": round((time.perf_counter() - t0) * 1000, 2), "at": time.time()}
        with self._snap_lock:
            self.snapshot["estop"] = out
        self._push({"type": "estop", "value": out})
        return out

    def _idle(self) -> None:
        run = self.snapshot["services"].get("run")
        if run and run.get("alive") and (run.get("data") or {}).get("state") in LIVE_RUN:
            raise Refused("a run is live: pause or abort it before moving by hand", code="run_live")

    def _act(self, kind: str, args: Any) -> dict[str, Any]:
        lab = self.lab
        assert lab is not None
        if kind == "estop":
            return self._estop()
        if kind in ("reset", "run", "pause") and args.cell:
            lab = lab.for_cell(args.cell)
        if kind == "reset":
            return lab.reset(args.service)
        if kind in ("run", "pause"):
            return lab.call("run", "pause" if kind == "pause" else args.verb, timeout=10)
        if kind in ("approve", "reject"):
            return lab.call("ceid", kind, version=args.version, timeout=10)
        if kind == "edit":
            return lab.call("ceid", "edit", version=args.version, index=args.index,
                            candidate=parse_candidate(args.candidate), timeout=10)
        self._idle()
        if kind == "home":
            return lab.gantry.home()
        return lab.call("gantry", "to_well", labware=args.labware, well=args.well, where="above", timeout=120)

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
        if role == "operator" and session.role != "operator":
            raise Refused(f"{kind}: needs an operator login", code="not_operator")
        try:
            args = model.model_validate({k: v for k, v in msg.items() if k not in ("type", "id")})
        except ValidationError as exc:
            raise from_validation(exc) from None
        assert self.loop is not None
        pool = self._estop_pool if kind == "estop" else self._cmd_pool
        ok, error = True, None
        try:
            return await self.loop.run_in_executor(pool, self._act, kind, args)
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
            app = web.Application(client_max_size=64 * 1024)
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

    async def _heartbeat(self) -> None:
        while True:
            self._broadcast(json.dumps({"type": "hb", "t": time.time()}))
            await asyncio.sleep(HEARTBEAT_S)

    def _session(self, request: web.Request) -> Session:
        return self.sessions.get_or_new(request.cookies.get(COOKIE))

    def _with_cookie(self, resp: web.StreamResponse, s: Session) -> web.StreamResponse:
        resp.set_cookie(COOKIE, s.token, httponly=True, samesite="Strict", secure=bool(self.cc.tls_cert))
        return resp

    async def _page(self, request: web.Request) -> web.StreamResponse:
        s = self._session(request)
        mode = "login" if self.cc.view_login and s.role != "operator" else "console"
        html = (resources.files(__package__) / "static" / "index.html").read_text()
        for key, value in (("csrf", s.csrf), ("role", s.role), ("user", s.user or ""), ("mode", mode)):
            html = html.replace("{{" + key + "}}", value)
        resp = web.Response(text=html, content_type="text/html",
                            headers={"Cache-Control": "no-store", "X-Frame-Options": "DENY",
                                     "Content-Security-Policy": "default-src 'self'; connect-src 'self' ws: wss:; "
                                     "frame-src *; img-src 'self' data:; style-src 'self'"})
        return self._with_cookie(resp, s)

    async def _static(self, request: web.Request) -> web.StreamResponse:
        name = request.match_info["name"]
        if name not in ("console.js", "console.css"):
            raise web.HTTPNotFound()
        body = (resources.files(__package__) / "static" / name).read_bytes()
        return web.Response(body=body, content_type="text/javascript" if name.endswith(".js") else "text/css")

    async def _login(self, request: web.Request) -> web.StreamResponse:
        s = self._session(request)
        form = await request.post()
        if not s.csrf_ok(form.get("csrf")):
            raise web.HTTPForbidden(text="missing or wrong CSRF token: reload the page")
        user, password = str(form.get("user", "")), str(form.get("password", ""))
        assert self.loop is not None
        fresh = await self.loop.run_in_executor(self._cmd_pool, self.sessions.login, s, user, password)
        self.emit("operator", {"user": user, "action": "login", "ok": fresh is not None,
                               "error": None if fresh else "refused"})
        if fresh is None:
            raise web.HTTPSeeOther("/?login=failed")
        raise self._with_cookie(web.HTTPSeeOther("/"), fresh)  # type: ignore[misc]

    async def _logout(self, request: web.Request) -> web.StreamResponse:
        s = self._session(request)
        form = await request.post()
        if not s.csrf_ok(form.get("csrf")):
            raise web.HTTPForbidden(text="missing or wrong CSRF token: reload the page")
        self.sessions.logout(s)
        raise web.HTTPSeeOther("/")

    async def _post_estop(self, request: web.Request) -> web.StreamResponse:
        """The page's fallback when its WebSocket is down. A stop must not be refused for a token a restarted
        gateway forgot: the page's own origin (which browsers send and other sites cannot forge) also passes."""
        s = self.sessions.get_or_new(request.cookies.get(COOKIE))
        same_origin = request.headers.get("Origin") == _own_origin(request)
        if not (same_origin or s.csrf_ok(request.headers.get("X-CSRF-Token"))):
            raise web.HTTPForbidden(text="missing or wrong CSRF token: reload the page")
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
        # A browser names the page's origin; it must be this one (clients without a browser send none).
        if request.headers.get("Origin", _own_origin(request)) != _own_origin(request):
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
