"""`rainbot-svc export LOG --to DIR`: one table per stream of a bus log, with UTC timestamps, for pandas.

Tables: gantry_positions, gcode, sensor_<name> (one column per channel), events, observations,
proposals, run_docs (what each run's engine said), states (every service's state but the gantry's positions),
and unknown (samples of no known shape, kept as their raw payload). CSV (ISO 8601 times) or Parquet
(timestamp[ns, UTC]).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ...shared import messages as m
from ...shared.errors import RainbotError
from .buslog import Record


def utc(t_ns: int) -> str:
    return datetime.fromtimestamp(t_ns // 1_000_000_000, UTC).strftime("%Y-%m-%dT%H:%M:%S.") + \
        f"{t_ns % 1_000_000_000:09d}Z"


def _row(rec: Record, d: dict[str, Any]) -> tuple[str, dict[str, Any]] | None:
    parts = rec.key.split("/")[2:]
    service, kind = parts[0], "/".join(parts[1:])
    base = {"t_ns": rec.t_ns}
    if kind == "state" and service == "gantry":
        x, y, z = d["data"]["position"] or (None, None, None)
        return "gantry_positions", {**base, "x": x, "y": y, "z": z, "moving": d["data"]["moving"],
                                    "homed_axes": d["data"]["homed_axes"]}
    if kind == "state":
        return "states", {**base, "service": d["service"], "seq": d["seq"], "estopped": d["estopped"],
                          "busy": d["busy"], "fault": d["fault"], "data": json.dumps(d["data"], default=str)}
    if kind == "event":
        return "events", {**base, "service": d["service"], "op": d["op"], "kind": d["kind"],
                          "data": json.dumps(d.get("data", {}), default=str)}
    if service == "gantry" and kind == "gcode":
        return "gcode", {**base, "dir": d["dir"], "line": d["line"]}
    if service == "sensor" and kind == "reading":
        return f"sensor_{d['sensor']}", {**base, "seq": d["seq"], **dict(zip(d["channels"], d["counts"], strict=True)),
                                         "saturated": " ".join(d["saturated"])}
    if service == "ceid" and kind == "observation":
        return "observations", {**base, "trial": d["trial"], "candidate": "/".join(map(str, d["candidate"])),
                                "value": d["value"], "best": d["best"], "spectrum": json.dumps(d["spectrum"])}
    if service == "ceid" and kind == "proposal":
        return "proposals", {**base, "trial": d["trial"], "status": d["status"], "batch": json.dumps(d["batch"])}
    if service == "run" and kind == "doc":
        return "run_docs", {**base, "item": d["item"], "run_id": d["run_id"], "kind": d["doc"].get("kind"),
                            "doc": json.dumps(d["doc"], default=str)}
    return None


def tables(records: Iterable[Record]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for rec in records:
        try:
            d = m.raw_decode(rec.payload, rec.encoding)
            found = _row(rec, d) if isinstance(d, dict) else None
        except (RainbotError, KeyError, TypeError, ValueError, IndexError):
            found = None
        if found is None and not rec.key.endswith(("/run/deck", "/ceid/target")):
            found = "unknown", {"t_ns": rec.t_ns, "key": rec.key, "encoding": rec.encoding,
                                "payload_hex": rec.payload.hex()}
        if found is not None:
            out.setdefault(found[0], []).append(found[1])
    return out


def write(tabs: dict[str, list[dict[str, Any]]], to: Path, fmt: str) -> list[Path]:
    to.mkdir(parents=True, exist_ok=True)
    written = []
    for name, rows in tabs.items():
        columns = list(dict.fromkeys(k for r in rows for k in r))
        if fmt == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            cols = {c: [r.get(c) for r in rows] for c in columns if c != "t_ns"}
            table = pa.table({"utc": pa.array([r["t_ns"] for r in rows], pa.timestamp("ns", tz="UTC")), **cols})
            path = to / f"{name}.parquet"
            pq.write_table(table, path)
        else:
            path = to / f"{name}.csv"
            with path.open("w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(["utc", *(c for c in columns if c != "t_ns")])
                for r in rows:
                    w.writerow([utc(r["t_ns"]), *(r.get(c) for c in columns if c != "t_ns")])
        written.append(path)
    return written
