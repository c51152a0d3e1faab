"""Typed message schemas and their codec (msgpack maps; JSON read and answered for any client that speaks it).

Every message carries the schema version `v` and a UTC time stamp `ts`; commands and everything
that answers them carry the operation id `op`. Field lists: docs/keys.md.
"""

from __future__ import annotations

import json
import uuid
from datetime import UTC, datetime
from typing import Any, Literal, TypeVar

import msgpack
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .errors import BadInput, from_validation

SCHEMA_VERSION = 1
MSGPACK = "application/msgpack"
JSON = "application/json"


def utcnow() -> str:
    return datetime.now(UTC).isoformat(timespec="microseconds").replace("+00:00", "Z")


def new_op() -> str:
    return uuid.uuid4().hex[:16]


class Message(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    v: int = SCHEMA_VERSION
    ts: str = Field(default_factory=utcnow)

    @field_validator("v")
    @classmethod
    def _version(cls, v: int) -> int:
        if v != SCHEMA_VERSION:
            raise ValueError(f"schema version must be {SCHEMA_VERSION}")
        return v

    @field_validator("ts")
    @classmethod
    def _utc(cls, ts: str) -> str:
        try:
            t = datetime.fromisoformat(ts.replace("Z", "+00:00"))
        except ValueError as exc:
            raise ValueError("must be an ISO 8601 time stamp") from exc
        if t.utcoffset() is None or t.utcoffset().total_seconds() != 0:
            raise ValueError("must be in UTC (suffix Z or +00:00)")
        return ts


class Command(Message):
    """A query's payload on `.../cmd/<verb>`. An empty payload means `{}` arguments."""

    op: str = Field(default_factory=new_op, min_length=1, max_length=64)
    args: dict[str, Any] = Field(default_factory=dict)


class Reply(Message):
    op: str
    ok: Literal[True] = True
    result: dict[str, Any] = Field(default_factory=dict)


class ErrorReply(Message):
    op: str
    ok: Literal[False] = False
    kind: str = "error"  # family: bad_input, refused, estopped, device, timeout, error
    code: str
    message: str
    field: str | None = None


class State(Message):
    service: str
    seq: int
    actuator: bool
    estopped: bool
    latched_why: str | None = None  # why it is latched (an e-stop, an unclean end, the guardian)
    busy: bool
    fault: str | None = None
    data: dict[str, Any] = Field(default_factory=dict)
    # Where the service runs (a second one refuses to start under the same key, naming this one's place).
    host: str | None = None
    pid: int | None = None


class Event(Message):
    service: str
    op: str | None = None
    kind: str
    data: dict[str, Any] = Field(default_factory=dict)


class EStopAck(Message):
    service: str
    op: str
    latched: bool
    halt_ms: float


class Lease(Message):
    """`<cell>/lease/<holder>`: the process driving a run is alive (put every ttl_s/4 while it runs).
    Every actuator halts and latches when a held lease goes unrenewed for ttl_s (the dead-man);
    `held: false` lets go of it cleanly (the run ended, or its process was stopped on purpose)."""

    holder: str = Field(min_length=1, max_length=32)
    run_id: str = Field(min_length=1, max_length=128)
    ttl_s: float = Field(gt=0, le=60)
    held: bool = True


# Streams (puts), one schema per key: docs/keys.md.
class GcodeLine(Message):
    """`<cell>/gantry/gcode`: every G-code line sent to the printer and every response line."""

    dir: Literal["tx", "rx"]
    line: str


class SensorReading(Message):
    """`<cell>/sensor/reading`: one raw reading, at the sensor's own rate."""

    sensor: str
    seq: int
    channels: list[str]
    counts: list[int]
    saturated: list[str]  # the channels at full scale


class CameraPosition(Message):
    """`<cell>/camera/position`: the carriage marker measured in one frame, beside where the gantry says it is."""

    frame: int
    marker_seen: bool
    measured: tuple[float, float] | None  # X/Y, mm (None: not seen, or no calibration)
    commanded: tuple[float, float, float] | None  # the gantry's last reported X/Y/Z at the frame's time
    residual_mm: float | None  # |measured - commanded| in X/Y
    at_rest: bool  # the gantry still for the camera's settle time


class Observation(Message):
    """`<cell>/ceid/observation`: one measured experiment of a campaign."""

    trial: int
    candidate: list[int]
    value: float
    best: float
    spectrum: list[float]


class Target(Message):
    """`<cell>/ceid/target`: the spectrum a campaign matches (its formulation, when it was made here)."""

    spectrum: list[float]
    wavelengths: list[float]
    candidate: list[int] | None = None


class RunDoc(Message):
    """`<cell>/run/doc`: one document of the run in hand (what its engine says: a unit begun, a line, a record, a
    question for the operator, the end), for the terminals that follow it."""

    item: str
    run_id: str
    doc: dict[str, Any]


class DeckSnapshot(Message):
    """`<cell>/run/deck`: the tracked deck after a change: tips used, every non-empty well's contents (uL by
    liquid), and the deck file it tracks (so a twin on another host draws the labware)."""

    used: list[str]
    contents: dict[str, dict[str, float]]
    spec: dict[str, Any]


class Proposal(Message):
    """`<cell>/ceid/proposal`: a batch a campaign proposes (approve mode: republished after each edit)."""

    trial: int  # the first trial number the batch would take
    batch: list[list[int]]
    status: Literal["pending", "approved", "rejected", "auto"]
    version: int = 0  # approve mode: each publication of the batch (an edit makes a new one)


M = TypeVar("M", bound=BaseModel)


def encode(msg: BaseModel, encoding: str = MSGPACK) -> bytes:
    data = msg.model_dump(mode="json")
    if encoding == JSON:
        return json.dumps(data).encode()
    return msgpack.packb(data, use_bin_type=True)


def payload_encoding(payload: bytes, declared: object = None) -> str:
    """JSON when the sender declared it, or when the payload is JSON text whatever it declared (tools such
    as zenoh-cli declare nothing): a msgpack map starts with 0x8_, 0xde or 0xdf, never with `{`."""
    if str(declared or "").split(";")[0].strip() in (JSON, "text/json"):
        return JSON
    return JSON if payload.lstrip()[:1] == b"{" else MSGPACK


def raw_decode(payload: bytes, encoding: object = None) -> Any:
    """Bytes to a plain value, in the encoding `payload_encoding` finds."""
    enc = payload_encoding(payload, encoding)
    try:
        if enc == JSON:
            return json.loads(payload.decode("utf-8"))
        return msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # every codec failure is a bad input, never a crash
        kind = "JSON" if enc == JSON else "msgpack"
        raise BadInput(f"payload: not valid {kind} ({exc.__class__.__name__}: {exc})", field="payload") from exc


def zenoh_cli_decoder(_key: object, payload: bytes) -> str:
    """zenoh-cli's `--decoder rainbot` (an entry point): any rainbot payload, msgpack or JSON, as one JSON line."""
    return json.dumps(raw_decode(payload))


def decode(payload: bytes, model: type[M], encoding: object = None) -> M:
    data = raw_decode(payload, encoding)
    if not isinstance(data, dict):
        raise BadInput(f"payload: must be a map, got {type(data).__name__}", field="payload")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise from_validation(exc) from exc


class Args(BaseModel):
    """Base of every command's argument schema: no unknown fields, no NaN, no silent coercion."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True, frozen=True)


def parse_args(model: type[M], args: dict[str, Any]) -> M:
    try:
        return model.model_validate(args)
    except ValidationError as exc:
        raise from_validation(exc, prefix="args.") from exc
