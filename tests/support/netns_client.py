"""A Lab session inside a network namespace, driven by JSON lines on stdin (tests/support/netns.py).

    python -m tests.support.netns_client CONFIG

First line out: {"ready": true} or {"error": ...} (the session could not open; then it exits). Then one
answer line per request line {"action": ..., ...}; an error of ours comes back as {"error": {...}}.
"""

from __future__ import annotations

import http.cookiejar
import json
import os
import sys
import time
import urllib.error
import urllib.request
from typing import Any

from rainbot.lab import Lab
from rainbot.shared.deadman import LeaseHolder
from rainbot.shared.errors import RainbotError

from ..conftest import in_background

BROWSER = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(http.cookiejar.CookieJar()))


def _error(exc: BaseException) -> dict[str, Any]:
    return {"error": {"type": type(exc).__name__, "message": str(exc), "code": getattr(exc, "code", None)}}


def answer(lab: Lab, req: dict[str, Any], seen: dict[str, list], held: dict[str, LeaseHolder]) -> dict[str, Any]:
    act = req["action"]
    if act == "alive":
        return {"alive": sorted(lab.alive())}
    if act == "state":
        st = lab.state(req["service"])
        return {"state": None if st is None else st.model_dump(mode="json")}
    if act == "call" and req.get("background"):  # a long command, while this client does other things
        in_background(lambda: answer(lab, {**req, "background": False}, seen, held), RainbotError)
        return {"started": True}
    if act == "call":
        timeout = req.get("timeout", 30.0)
        return {"result": lab.call(req["service"], req["verb"], timeout=timeout, **req.get("args", {}))}
    if act == "estop":
        t0 = time.perf_counter()
        res = lab.estop(timeout=req.get("timeout", 1.0))
        return {"ok": res.ok, "latched": sorted(n for n, a in res.acks.items() if a.latched),
                "latency_ms": res.latency_ms, "call_ms": (time.perf_counter() - t0) * 1000,
                "missing": sorted(res.missing), "unconfirmed": sorted(res.unconfirmed)}
    if act == "estop_all_cells":
        return {"cells": {c: sorted(n for n, a in r.acks.items() if a.latched)
                          for c, r in lab.estop_all_cells(timeout=req.get("timeout", 1.0)).items()}}
    if act == "raw_get":  # a query as any Zenoh client could send it, past our client's own checks
        replies = lab.session.get(req["key"], payload=req.get("payload", "").encode(), timeout=req.get("timeout", 1.0))
        return {"ok_replies": sum(1 for r in replies if r.ok is not None)}
    if act == "put":
        lab.session.put(req["key"], req["payload"].encode(), encoding="application/json")
        return {"put": True}
    if act == "watch":
        seen.setdefault(req["key"], [])
        lab.subscribe(req["key"], lambda k, d: seen[req["key"]].append(d))
        return {"watching": req["key"]}
    if act == "seen":
        return {"seen": seen.get(req["key"], [])}
    if act == "answer":  # a queryable answering every query on `key` with `payload`, on `reply_key`
        reply_key = req.get("reply_key", req["key"])
        held[f"answer {req['key']}"] = lab.session.declare_queryable(  # type: ignore[assignment]
            req["key"], lambda q: q.reply(reply_key, req["payload"].encode(), encoding="application/json"))
        return {"answering": req["key"]}
    if act == "status":
        return {"status": {n: None if st is None else st.estopped for n, st in lab.status().items()}}
    if act == "http":  # a plain HTTP request from this host, as a browser or a script would send it
        request = urllib.request.Request(req["url"], data=req.get("body", "").encode() if req.get("method") == "POST"
                                         else None, headers=req.get("headers", {}), method=req.get("method", "GET"))
        try:
            with BROWSER.open(request, timeout=req.get("timeout", 10)) as r:  # its cookies kept, redirects followed
                return {"status": r.status, "url": r.geturl(), "headers": dict(r.headers),
                        "body": r.read().decode()[:20000]}
        except urllib.error.HTTPError as exc:
            return {"status": exc.code, "headers": dict(exc.headers), "body": exc.read().decode()[:2000]}
    if act == "hold":  # what a run's driver does (lab/engine.py), without the run
        held["run"] = LeaseHolder(lab.session, lab.keys, "run", req["run_id"], lab.config.zenoh.deadman_s)
        return {"held": req["run_id"]}
    if act == "release":
        held.pop("run").release()
        return {"released": True}
    raise ValueError(f"unknown action {act!r}")



def main() -> int:
    # The answers get their own copy of stdout; fd 1 goes to stderr, where Zenoh's own logs then land.
    out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)

    def say(msg: dict[str, Any]) -> None:
        out.write(json.dumps(msg, default=str) + "\n")
        out.flush()

    try:
        lab = Lab.connect(sys.argv[1])
    except RainbotError as exc:
        say(_error(exc))
        return 0
    seen: dict[str, list] = {}
    held: dict[str, LeaseHolder] = {}
    with lab:
        say({"ready": True})
        for line in sys.stdin:
            try:
                reply = answer(lab, json.loads(line), seen, held)
            except (RainbotError, ValueError, KeyError) as exc:
                reply = _error(exc)
            say(reply)
    return 0


if __name__ == "__main__":
    sys.exit(main())
