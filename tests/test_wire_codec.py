"""The message codec at the edge: raw payloads over a real session, msgpack and JSON."""

from __future__ import annotations

import json
import sys

import msgpack
import zenoh
from rainbot.shared import messages as m

from .conftest import wait_for


def raw_get(lab, key: str, payload: bytes, encoding: str):
    replies = list(lab.session.get(key, payload=payload, encoding=zenoh.Encoding(encoding), timeout=5))
    assert len(replies) == 1
    return replies[0]


def test_json_commands_from_stock_tools_and_malformed_payloads(procs, router, lab):
    path, _ = router
    procs.start([sys.executable, "-m", "tests.support.actuator", "--config", str(path), "--name", "act1"], "act1")
    wait_for(lambda: "act1" in lab.alive(), 15, "act1 alive")
    key = lab.keys.cmd("act1", "set")

    rep = raw_get(lab, key, json.dumps({"v": 1, "op": "abc", "ts": m.utcnow(), "args": {"level": 7}}).encode(),
                  "application/json")
    assert rep.ok is not None
    body = json.loads(rep.ok.payload.to_bytes())  # answered in JSON, as asked
    assert body["ok"] is True and body["op"] == "abc" and body["result"] == {"level": 7}

    bad = [
        (b"\xc1\xff", "application/msgpack", "payload"),
        (b"{not json", "application/json", "payload"),
        (msgpack.packb([1, 2]), "application/msgpack", "payload"),
        (msgpack.packb({"v": 2, "args": {}}), "application/msgpack", "v"),
        (msgpack.packb({"v": 1, "ts": "2026-01-01T00:00:00+02:00", "args": {}}), "application/msgpack", "ts"),
        (msgpack.packb({"v": 1, "args": {"level": 1}, "extra": 1}), "application/msgpack", "extra"),
    ]
    for payload, enc, field in bad:
        rep = raw_get(lab, key, payload, enc)
        assert rep.err is not None, payload
        err = m.raw_decode(rep.err.payload.to_bytes(), str(rep.err.encoding))
        assert err["ok"] is False and err["code"] == "bad_input" and err["field"] == field, err
    assert lab.state("act1").data["level"] == 7
