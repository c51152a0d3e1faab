"""Reading the real-klippy transcripts (tests/data/klipper, copied from ../shared/klipper) and replaying them.

A transcript is a sequence of sessions; each session is what a client wrote (`-> line [t=..]`) and
every line klippy wrote back (`<- text`), in order. Replaying sends the same lines at the same times
into our simulator's pty and records what comes back, so a test can compare the two streams line by
line and the latency of each command's `ok`.
"""

from __future__ import annotations

import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import serial

DATA = Path(__file__).resolve().parents[1] / "data" / "klipper"
_SEND = re.compile(r"^-> (?P<line>.*?)(?:\s{3}\[t=(?P<t>[\d.]+)\](?P<rest>.*))?$")
_RECV = re.compile(r"^\s+<- (?P<text>.*?)\s{3}\[(?P<stamp>[^\]]*)\](?P<rest>.*)$")
_OK_AFTER = re.compile(r"^\s+\[ok after (?P<s>[\d.]+)s\]")
_NO_OK = re.compile(r"^\s+\[NO ok within (?P<s>[\d.]+)s")


@dataclass
class Send:
    lines: list[str]
    t: float  # seconds after the pty was opened
    ok_after: float | None = None  # the real host's latency of this command's ok
    no_ok_within: float | None = None  # the real host sent no ok for this long
    pos: int = 0  # how many lines the real host had written before this was sent
    oks: int = 0  # how many oks the client had seen once this one's came (it waited for it, as ptyx.py did)


@dataclass
class Line:
    text: str
    answers: int | None  # index of the Send whose response this is (None: async, startup, trailing)
    is_ok: bool


@dataclass
class Session:
    title: str
    sends: list[Send] = field(default_factory=list)
    lines: list[Line] = field(default_factory=list)
    order: str | None = None  # klippy-pty-order: "X, then Y, then Z ..."


def parse(name: str) -> list[Session]:
    sessions: list[Session] = []
    cur: Session | None = None
    pending_write: list[str] = []
    last_send: int | None = None
    for raw in (DATA / name).read_text().splitlines():
        if raw.startswith("######## START") or raw.startswith("======== "):
            cur = Session(raw.strip("#= "))
            sessions.append(cur)
            last_send = None
            continue
        if cur is None and raw.startswith("# pty opened"):
            cur = Session("session")
            sessions.append(cur)
        if cur is None:
            continue
        if raw.startswith("==> order:"):
            cur.order = raw[len("==> order:"):].strip()
            continue
        if raw.startswith("-> "):
            mt = _SEND.match(raw)
            assert mt, raw
            if mt.group("t") is None:  # part of a group sent in one write
                pending_write.append(mt.group("line").strip())
                continue
            cur.sends.append(Send([*pending_write, mt.group("line").strip()], float(mt.group("t")), pos=len(cur.lines)))
            pending_write = []
            last_send = len(cur.sends) - 1 if "ONE write" not in (mt.group("rest") or "") else None
            continue
        mt = _RECV.match(raw)
        if mt:
            asynchronous = any(w in mt.group("rest") for w in ("(async", "(trailing", "(startup"))
            text = mt.group("text")
            line = Line(text, None if asynchronous else last_send, text == "ok" or text.startswith("ok "))
            cur.lines.append(line)
            if line.is_ok and line.answers is not None:
                cur.sends[line.answers].oks = sum(ln.is_ok for ln in cur.lines)
            continue
        if (mt := _OK_AFTER.match(raw)) and cur.sends:
            cur.sends[-1].ok_after = float(mt.group("s"))
        elif (mt := _NO_OK.match(raw)) and cur.sends:
            cur.sends[-1].no_ok_within = float(mt.group("s"))
            last_send = None  # what comes later was not this command's answer
        elif "(not waiting for ok)" in raw:
            last_send = None
    return sessions


@dataclass
class Received:
    text: str
    t: float


class Replayer:
    """A pyserial client on the simulator's pty: sends at the transcript's times, records every line."""

    def __init__(self, port: str) -> None:
        self.ser = serial.Serial(port, 250000, timeout=0.02)
        self.t0 = time.monotonic()
        self.got: list[Received] = []
        self.sent_at: list[float] = []
        self._stop = threading.Event()
        self._buf = b""
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            data = self.ser.read(self.ser.in_waiting or 1)
            if not data:
                continue
            now = time.monotonic() - self.t0
            self._buf += data
            *lines, self._buf = self._buf.split(b"\n")
            self.got.extend(Received(ln.decode().strip(), now) for ln in lines if ln.strip())

    def play(self, session: Session, tail_s: float = 0.6) -> None:
        # The recordings waited 1-2 s before the first command; so do we, less (nothing happens meanwhile).
        skip = max(0.0, session.sends[0].t - 0.3) if session.sends else 0.0
        self.t0 -= skip
        for s in session.sends:
            delay = s.t - (time.monotonic() - self.t0)
            if delay > 0:
                time.sleep(delay)
            self.sent_at.append(time.monotonic() - self.t0)
            self.ser.write(("\n".join(s.lines) + "\n").encode())
            deadline = time.monotonic() + 5
            while s.ok_after is not None and sum(r.text.startswith("ok") for r in self.got) < s.oks:
                assert time.monotonic() < deadline, f"no ok for {s.lines}"
                time.sleep(0.0005)
        time.sleep(tail_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.ser.close()


def normalise(text: str) -> str:
    """Step counts depend on the MCU: the transcripts' file-output MCU never triggers an endstop."""
    return re.sub(r"(stepper_[xyz]):-?\d+", r"\1:N", text) if text.startswith("// mcu:") else text


@dataclass
class HttpExchange:
    method: str
    path: str
    key: bool
    t: float
    code: int
    body: dict
    note: str = ""


_HTTP_SEND = re.compile(r"^-> (?P<m>GET|POST) (?P<path>\S+)\s+\(X-Api-Key: (?P<key>yes|NO)\) \[t=(?P<t>[\d.]+)\]"
                        r"\s*(?:# (?P<note>.*))?$")
_HTTP_CODE = re.compile(r"^<- HTTP (?P<code>\d+)")


def parse_http(name: str = "moonraker-http.txt") -> tuple[list[HttpExchange], float]:
    """The request/response pairs in order, and when (t) the restart polling found the host ready again."""
    import json

    out: list[HttpExchange] = []
    ready_at = 0.0
    lines = (DATA / name).read_text().splitlines()
    for i, raw in enumerate(lines):
        if raw.startswith("######## Appendix"):
            break
        if (mt := _HTTP_SEND.match(raw)) is not None:
            code = int(_HTTP_CODE.match(lines[i + 1]).group("code"))
            out.append(HttpExchange(mt.group("m"), mt.group("path"), mt.group("key") == "yes", float(mt.group("t")),
                                    code, json.loads(lines[i + 2]), mt.group("note") or ""))
        elif raw.startswith("[t=") and "HTTP 200" in lines[i + 1]:
            ready_at = float(raw[3:].split("..")[0])
    return out, ready_at


def http_appendix(name: str = "moonraker-http.txt") -> list[str]:
    """What klippy wrote on its own terminal while Moonraker drove it (every response but the oks)."""
    import ast

    text = (DATA / name).read_text().split("######## Appendix", 1)[1]
    out: list[str] = []
    for raw in text.splitlines():
        if raw.startswith("[t="):
            out.extend(ast.literal_eval(raw.split("] ", 1)[1]).splitlines())
    return out
