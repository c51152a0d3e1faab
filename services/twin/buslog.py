"""The bus log: every sample on rainbot/<cell>/** appended losslessly, for replay and offline analysis.

A file is a header line (format and creation time, which orders a folder's files) then records. A
record is `RBR1`, the body's length and CRC-32, and the body (msgpack: key, the sample's Zenoh
timestamp, the receive time, the encoding, the payload bytes). Each
record goes out in one write(2) as it arrives, so a SIGKILL loses at most the record being written:
the reader finds a short last record, skips it and says where. A record whose marker or checksum is
wrong is damage: reading stops there, with its byte offset, keeping everything before it.
"""

from __future__ import annotations

import os
import struct
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import msgpack

from ...shared.jsonlog import file_part

MAGIC = b"rainbot-buslog 1 "  # then the file's creation time (UTC ns, 20 digits) and a newline
HEADER_LEN = len(MAGIC) + 21
MARK = b"RBR1"
HEAD = struct.Struct("<4sII")  # marker, body length, crc32 of the body
MAX_BODY = 64 << 20  # no sample is this large: a bigger length is damage, not a record
SUFFIX = ".rblog"


@dataclass(frozen=True)
class Record:
    key: str
    zenoh_ts: str | None  # "<NTP64>/<zenoh id>" as the router stamped it, when it did
    rx_ns: int  # when the twin received it (UTC ns since the epoch)
    encoding: str
    payload: bytes

    @property
    def t_ns(self) -> int:
        """The sample's time: the Zenoh timestamp when present (the source's clock), else the receive time."""
        return ntp64_ns(self.zenoh_ts) if self.zenoh_ts else self.rx_ns

    def pack(self) -> bytes:
        body = msgpack.packb([self.key, self.zenoh_ts, self.rx_ns, self.encoding, self.payload], use_bin_type=True)
        return HEAD.pack(MARK, len(body), zlib.crc32(body)) + body


def ntp64_ns(zenoh_ts: str) -> int:
    """UTC ns from a Zenoh timestamp's NTP64 part (upper 32 bits: UNIX seconds; lower: the fraction)."""
    ntp = int(zenoh_ts.split("/", 1)[0])
    return (ntp >> 32) * 1_000_000_000 + (((ntp & 0xFFFFFFFF) * 1_000_000_000) >> 32)


class LogDamage(Exception):
    """Reading stopped at a damaged record; everything before `offset` was read."""

    def __init__(self, path: Path, offset: int, why: str) -> None:
        super().__init__(f"{path}: damaged at byte {offset}: {why}; the records before it were kept")
        self.path, self.offset, self.why = path, offset, why


@dataclass
class Tail:
    """How reading a file ended: cleanly, or at a partial last record (a kill mid-write), with where."""

    records: int = 0
    partial_at: int | None = None


def read_log(path: str | Path, tail: Tail | None = None) -> Iterator[Record]:
    """Every whole record of one file, in order. A short last record is skipped (noted in `tail`); a
    damaged one raises LogDamage after the records before it were yielded."""
    p = Path(path)
    tail = tail if tail is not None else Tail()
    with p.open("rb") as fh:
        data = fh.read()
    if not data.startswith(MAGIC) or data[HEADER_LEN - 1:HEADER_LEN] != b"\n":
        raise LogDamage(p, 0, "not a rainbot bus log (no header)")
    off = HEADER_LEN
    while off < len(data):
        if len(data) - off < HEAD.size:
            tail.partial_at = off
            return
        mark, n, crc = HEAD.unpack_from(data, off)
        if mark != MARK or n > MAX_BODY:
            raise LogDamage(p, off, "no record marker")
        body = data[off + HEAD.size: off + HEAD.size + n]
        if len(body) < n:
            tail.partial_at = off
            return
        if zlib.crc32(body) != crc:
            raise LogDamage(p, off, "checksum mismatch")
        try:
            key, zts, rx, enc, payload = msgpack.unpackb(body, raw=False)
            rec = Record(str(key), zts, int(rx), str(enc), bytes(payload))
        except (ValueError, TypeError, msgpack.UnpackException) as exc:
            raise LogDamage(p, off, f"undecodable record ({exc})") from None
        tail.records += 1
        yield rec
        off += HEAD.size + n


def created_ns(path: Path) -> int:
    """When a log file was started, from its header (a file without one sorts first and fails to read)."""
    with path.open("rb") as fh:
        head = fh.read(HEADER_LEN)
    try:
        return int(head[len(MAGIC):HEADER_LEN - 1]) if head.startswith(MAGIC) else 0
    except ValueError:
        return 0


def log_files(path: str | Path) -> list[Path]:
    """A log given as one file, or a folder of them (in the order they were started)."""
    p = Path(path)
    if p.is_dir():
        return sorted(p.glob(f"*{SUFFIX}"), key=lambda f: (created_ns(f), f.name))
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such log")
    return [p]


class LogReader:
    """The records of a log (a file or a folder), stopping at damage: after iterating, `damage` says where
    reading stopped (None when it did not) and `partial` lists files whose last record a kill cut short."""

    def __init__(self, path: str | Path) -> None:
        self.files = log_files(path)
        self.damage: LogDamage | None = None
        self.partial: list[tuple[Path, int]] = []
        self.records = 0

    def __iter__(self) -> Iterator[Record]:
        try:
            for f in self.files:
                tail = Tail()
                for rec in read_log(f, tail):
                    self.records += 1
                    yield rec
                if tail.partial_at is not None:
                    self.partial.append((f, tail.partial_at))
        except LogDamage as exc:
            self.damage = exc

    def report(self) -> str:
        """One line per thing a reader should know: partial last records, damage."""
        lines = [f"{f}: a partial last record at byte {off} (cut by a kill) was skipped" for f, off in self.partial]
        if self.damage is not None:
            lines.append(str(self.damage))
        return "\n".join(lines)


class BusLog:
    """Appends records to `<dir>/<cell>-<run>-<part>.rblog`, a new file per run and past `max_bytes`."""

    def __init__(self, directory: str | Path, cell: str, max_bytes: int = 256 << 20) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.cell, self.max_bytes = cell, max_bytes
        self.run = time.strftime("session-%Y%m%dT%H%M%SZ", time.gmtime())
        self.part = 0
        self.records = 0
        self.bytes = 0
        self._fd: int | None = None
        self._size = 0
        self.path = self._open()

    def _open(self) -> Path:
        while True:
            path = self.dir / f"{self.cell}-{self.run}-{self.part:03d}{SUFFIX}"
            if not path.exists():
                break
            self.part += 1  # a restarted twin never appends to (or overwrites) an earlier file
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_EXCL, 0o644)
        os.write(self._fd, MAGIC + f"{time.time_ns():020d}\n".encode())
        self._size = HEADER_LEN
        return path

    def _reopen(self) -> None:
        self.close()
        self.path = self._open()

    def for_run(self, run: str) -> None:
        """Samples from now on belong to this run (its id, as a safe file-name part, names the file)."""
        run = file_part(run) if run else run
        if run and run != self.run:
            self.run, self.part = run, 0
            self._reopen()

    def append(self, rec: Record) -> None:
        data = rec.pack()
        if self._size + len(data) > self.max_bytes and self._size > HEADER_LEN:
            self.part += 1
            self._reopen()
        assert self._fd is not None
        os.write(self._fd, data)
        self._size += len(data)
        self.records += 1
        self.bytes += len(data)

    def close(self) -> None:
        if self._fd is not None:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = None
