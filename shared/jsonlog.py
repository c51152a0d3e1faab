"""JSON on disk that survives a crash: append-only JSON-lines logs (campaigns, protocol runs), each record
flushed and fsynced before the next step, and whole files replaced atomically (references, deck state)."""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any


class JsonLog:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def append(self, record: dict[str, Any]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as fh:
            fh.write(json.dumps(record) + "\n")
            fh.flush()
            os.fsync(fh.fileno())

    def read(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                break  # a torn last line from a crash: everything before it stands
        return out


def file_part(text: str, limit: int = 64) -> str:
    """Text as part of a file's name: letters, digits, '-' and '_' kept, anything else '-' (no path escapes)."""
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in text)[:limit].strip("-") or "run"


def file_stamp() -> str:
    """Now, UTC, as part of a file's name (sorts as it happened): 20261222T174900Z."""
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())


def write_json_atomic(path: str | Path, data: Any, indent: int | None = None, sync: bool = True) -> None:
    """JSON, replaced whole (write_text_atomic)."""
    write_text_atomic(path, json.dumps(data, indent=indent), sync)


def write_text_atomic(path: str | Path, text: str, sync: bool = True) -> None:
    """Write to a temporary file, fsync, rename over `path`: readers see the old file or the new, never half.
    Each write has its own temporary file, so writers racing on one path (an e-stop and a reset in two
    threads) each replace it whole; the last rename wins. `sync=False`: no fsync (what must survive the
    process being killed, not the machine losing power: the simulated world)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=p.name + ".", suffix=".tmp")
    try:
        os.chmod(tmp, 0o644)  # as open() would make it (mkstemp's is owner-only)
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            if sync:
                os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
