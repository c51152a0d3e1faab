"""The run service's frontend in the lab client (`lab.run`): submit a protocol, follow it, work the queue, and hold a
live run whose operations a script sends one at a time (`lab.run.live(name)`; PyLabRobot, a notebook, the doctor
and a campaign's cells use it)."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable
from typing import Any

import zenoh

from ...lab.states import FINISHED
from ...shared import messages as m
from ...shared.errors import CommandTimeout, NotAlive, RainbotError, Refused
from ...shared.identity import received

POLL_S = 5.0  # each wait for an operation's end asks again after this long (the service answers meanwhile)
GONE_S = 60.0  # how long a live run's client keeps asking a run service that does not answer


class RunClient:
    service = "run"

    def __init__(self, lab: Any) -> None:
        self.lab = lab

    def _call(self, verb: str, timeout: float = 15.0, **args: Any) -> dict[str, Any]:
        return self.lab.call(self.service, verb, timeout=timeout, **args)

    def require(self) -> None:
        """The run service must be on this cell's bus."""
        if self.service not in self.lab.alive():
            raise NotAlive(f"no run service on cell {self.lab.config.cell!r}: it runs every protocol and owns the "
                           "deck (rainbot-svc up starts it, or rainbot-svc run-service -c BENCH.toml)")

    # ----------------------------------------------------------------- the queue
    def submit(self, protocol: dict[str, Any], digest: str, source: str = "", log: str | None = None,
               resume: str | None = None, at: int | None = None) -> dict[str, Any]:
        args: dict[str, Any] = {"protocol": protocol, "digest": digest, "source": source}
        for k, v in (("log", log), ("resume", resume), ("at", at)):
            if v is not None:
                args[k] = v
        return self._call("submit", **args)

    def queue(self) -> dict[str, Any]:
        return self._call("queue")

    def item(self, ref: str) -> dict[str, Any]:
        return self._call("item", item=ref)

    def state(self) -> dict[str, Any]:
        st = self.lab.state(self.service)
        return st.data if st is not None else {}

    def deck(self, action: str = "show", rack: str | None = None) -> dict[str, Any]:
        return self._call("deck", action=action, **({"rack": rack} if rack else {}))

    def live(self, name: str, wait_on_failure: bool = False, on_doc: Callable[[dict[str, Any]], None] | None = None,
             started: Callable[[str], None] | None = None, touches: list[str] | None = None) -> LiveRun:
        """A live run held by this process; returns once it has started (homed, the cone cleared). `touches`:
        the wells or labware it will draw from or fill (checked against the bench first; None: every well)."""
        return LiveRun(self.lab, name, wait_on_failure, on_doc, started, touches)


class Docs:
    """The run service's documents for one item (a subscriber from before the item exists, so none is missed)."""

    def __init__(self, lab: Any, fn: Callable[[dict[str, Any]], None]) -> None:
        self.item: str | None = None
        self._early: list[m.RunDoc] = []
        self._fn = fn
        self._lock = threading.Lock()
        self._sub = lab.session.declare_subscriber(lab.keys.run_doc(), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            got = received(sample.key_expr, sample.payload.to_bytes(), m.RunDoc, str(sample.encoding))
        except RainbotError:
            return
        if got is None:
            return
        with self._lock:
            if self.item is None:
                self._early.append(got[1])
                return
        if got[1].item == self.item:
            self._fn(got[1].doc)

    def follow(self, item: str) -> None:
        with self._lock:
            self.item, early = item, self._early
            self._early = []
        for doc in early:
            if doc.item == item:
                self._fn(doc.doc)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass


class LiveRun:
    """A run of the run service that this process drives: a liveliness token (while this process lives and
    answers, the run goes on; once it goes, the run pauses at the unit in hand), then one operation at a time."""

    def __init__(self, lab: Any, name: str, wait_on_failure: bool = False,
                 on_doc: Callable[[dict[str, Any]], None] | None = None,
                 started: Callable[[str], None] | None = None, touches: list[str] | None = None) -> None:
        self.lab = lab
        self.client = f"c{uuid.uuid4().hex[:12]}"
        self.seq = 0
        self.run_id: str | None = None  # the engine's name for the run (its files', the twin's), once it started
        self.ended = False
        self.outcome: dict[str, Any] | None = None
        self._token = lab.session.liveliness().declare_token(lab.keys.run_client(self.client))
        self._seen_alive()
        self._docs = Docs(lab, on_doc) if on_doc is not None else None
        self._started = False
        self._watch = lab.session.declare_subscriber(lab.keys.state("run"), self._on_state)
        try:
            lab.run.require()
            res = lab.call("run", "open", timeout=15.0, name=name, client=self.client,
                           wait_on_failure=wait_on_failure, **({} if touches is None else {"touches": touches}))
            self.item, self.log = res["item"], res["log"]
            if self._docs is not None:
                self._docs.follow(self.item)
            self._wait_started(started)
        except BaseException:
            self._let_go()
            raise

    def _seen_alive(self, timeout: float = 5.0) -> None:
        """Until the router has this client's token (the run service will look for it)."""
        key, deadline = self.lab.keys.run_client(self.client), time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(r.ok is not None for r in self.lab.session.liveliness().get(key, timeout=1.0)):
                return
            time.sleep(0.05)

    def _wait_started(self, started: Callable[[str], None] | None) -> None:
        """Until the run is in hand and past its start (homed, the cone cleared: setup is done), or it ended."""
        said = None
        while True:
            st = self.lab.run.state()
            ours = st.get("item") == self.item
            if ours and st.get("state") == "running":
                self.run_id = st.get("run_id")
                self._started = True
                return
            it = self.lab.run.item(self.item)
            if it["state"] not in ("queued", "running"):
                self.ended = True
                raise Refused(f"the run ended before it began ({it['state']}: {it.get('error') or it.get('note')})",
                              code="run_ended")
            now = ("queued" if it["state"] == "queued" else
                   f"waiting for the operator: {st.get('error') or st.get('message')}" if ours and st.get("state") in
                   ("waiting", "paused") else None)
            if started is not None and now is not None and now != said:
                started(f"queued behind {st.get('plan') or 'another run'} (rainbot-svc queue)" if now == "queued"
                        else now)
            said = now or said
            time.sleep(0.1)

    def do(self, op: dict[str, Any]) -> dict[str, Any]:
        """Run one operation (ops.py) as the run's next unit; its result, or the error that refused or ended it."""
        if self.ended:
            raise Refused(f"the run has ended ({self._why()})", code="run_ended")
        self.seq += 1
        quiet_since: float | None = None
        while True:
            try:
                r = self.lab.call("run", "op", timeout=POLL_S + 10.0, item=self.item, seq=self.seq, op=op,
                                  wait_s=POLL_S)
            except (CommandTimeout, NotAlive):  # asked again with the same seq: it is not queued twice
                quiet_since = quiet_since or time.monotonic()
                if time.monotonic() - quiet_since > GONE_S:
                    raise
                time.sleep(0.5)
                continue
            except RainbotError as exc:
                if exc.code in ("run_ended", "aborted"):
                    self.ended = True
                raise
            quiet_since = None
            if r.get("done"):
                self.lab.apply_deck(r.get("deck"))
                return r.get("result", {})

    def _why(self) -> str:
        try:
            it = self.lab.run.item(self.item)
        except RainbotError as exc:
            return str(exc)
        return f"{it['state']}" + (f": {it.get('error') or it.get('note')}" if it.get("error") or it.get("note")
                                   else "")

    def _on_state(self, sample: zenoh.Sample) -> None:
        """The run service's state: once this run has started, another (or none) in hand means it ended."""
        try:
            got = received(sample.key_expr, sample.payload.to_bytes(), m.State, str(sample.encoding))
        except RainbotError:
            return
        if got is not None and self._started and got[1].data.get("item") != self.item:
            self.ended = True

    def finished(self) -> bool:
        """Whether the run has ended (an operator's abort, a failure): from the service's published state, so it
        costs nothing to ask often."""
        return self.ended

    def abort(self) -> None:
        """Abort this run, if it is the one in hand (a campaign giving up a cell); on a thread of its own, so a
        run service that no longer answers holds up nobody."""
        if self.ended:
            return

        def ask() -> None:
            try:
                if self.lab.run.state().get("item") == self.item:
                    self.lab.call("run", "abort", timeout=10.0)
            except RainbotError:
                pass

        threading.Thread(target=ask, name=f"abort-{self.item}", daemon=True).start()

    def close(self, timeout: float = 60.0) -> dict[str, Any] | None:
        """Done: the run ends once what was asked is done; how it ended (None if that is not known in
        `timeout`: the run service gone)."""
        try:
            if not self.ended:
                self.lab.call("run", "close", timeout=10.0, item=self.item)
            deadline = time.monotonic() + timeout
            while self.outcome is None and time.monotonic() < deadline:
                it = self.lab.run.item(self.item)
                if it["state"] in (*FINISHED, "removed"):
                    self.outcome = it
                else:
                    time.sleep(0.1)
        except RainbotError:
            pass  # the service gone: it holds the run, and says how it ended when it is back
        finally:
            self._let_go()
        return self.outcome

    def _let_go(self) -> None:
        self.ended = True
        for undo in (self._token.undeclare, self._watch.undeclare, self._docs.close if self._docs else None):
            if undo is None:
                continue
            try:
                undo()
            except Exception:
                pass

    def __enter__(self) -> LiveRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
