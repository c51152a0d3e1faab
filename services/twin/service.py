"""`rainbot-svc twin`: the live twin. Every sample on rainbot/<cell>/** is appended to the bus log as it
arrives (on Zenoh's thread: nothing received is lost to a kill), then drawn by the scene on a thread of
its own into a Rerun recording that streams to a served viewer and to an .rrd file.

A fleet's twin (`--cells a,b` or `--all-cells`) watches several cells: one bus log and one scene per cell
(its entities under `<cell>/`), and an overview of them all (overview.py).
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections import deque
from datetime import timedelta
from pathlib import Path
from typing import Any

import zenoh

from ...shared import messages as m
from ...shared.config import BenchConfig
from ...shared.errors import RainbotError
from ...shared.keys import PREFIX
from ...shared.service import Service
from ..gantry.config import GantryConfig
from .buslog import BusLog, Record
from .viewer import RerunServer, ServeOptions, ViewerPage

LAG_WINDOW = 2000  # gantry states whose draw lag is kept for the percentiles in the state
# Rerun's web viewer takes in chunks for ~10 ms a frame, and software WebGL draws one to four frames a second; a
# stream to a viewer is cut into chunks every 8 ms by default, nearly one per log call. Cut every 500 ms, each
# entity that changes is at most 2 chunks a second while the gantry moves; the scene flushes when the gantry comes
# to rest, so a motion's end does not wait for the cut (at 250 ms and no flush at rest, a gantry making four short
# moves a second sent ~18 chunks a second and a 1280x800 viewer fell further behind each minute).
FLUSH_TICK_S = 0.5


def open_recording(cell: str, rrd: Path, grpc_url: str | None, cells: list[str] | None = None,
                   camera: bool = True) -> Any:
    """A Rerun recording to the file (and the served viewer: live, its cursor following the newest data), with
    the default layout (a fleet's: `cells`; the camera's panels only with a camera)."""
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    import rerun as rr

    from .scene import blueprint

    rrd.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("rainbot", recording_id=f"{cell}-{int(time.time())}",
                             batcher_config=rr.ChunkBatcherConfig(flush_tick=timedelta(seconds=FLUSH_TICK_S)))
    sinks: list[Any] = [rr.FileSink(str(rrd))]
    if grpc_url:
        sinks.append(rr.GrpcSink(grpc_url))
    rec.set_sinks(*sinks, default_blueprint=blueprint(cells, live=grpc_url is not None, camera=camera))
    return rec


def make_scene(rec: Any, config: BenchConfig) -> Any:
    """The scene with the deck drawn from this host's deck file and state when they are here (a twin on
    another host draws them from the lab's first deck message)."""
    from ...shared.clock import Clock
    from ..gantry.config import bench_deck
    from .scene import Scene

    gantry = GantryConfig.of(config)
    state_path = config.path(config.deck_state)
    spec = None
    if config.path(config.deck).exists():
        deck = bench_deck(config, state=state_path.exists())
        spec = deck.spec
    scene = Scene(rec, gantry.limits, spec, Clock.of(config), bed_axis=gantry.bed_axis)
    if spec is not None and state_path.exists():
        snap = deck.snapshot()
        scene.draw(f"rainbot/{config.cell}/run/deck", time.time_ns(),
                   {"used": snap["used"], "contents": snap["contents"], "spec": spec.model_dump(mode="json")})
    return scene


def decoded(rec: Record) -> Any:
    """A logged sample's payload as data (a camera frame: its JPEG); one that is not msgpack or JSON is drawn
    as its first bytes."""
    if str(rec.encoding).split(";")[0] == "image/jpeg":
        return {"jpeg": rec.payload}
    try:
        return m.raw_decode(rec.payload, rec.encoding)
    except RainbotError:
        return {"undecodable": rec.payload[:64].hex()}


class TwinService(Service):
    name = "twin"
    actuator = False

    def __init__(self, config: BenchConfig, out_dir: str | Path, serve: ServeOptions | None = None,
                 max_log_bytes: int = 256 << 20, cells: list[str] | None = None) -> None:
        super().__init__(config)
        self.fleet = cells is not None  # None: this bench; []: every cell on the network; else those named
        self.wanted: list[str] = list(cells or [])
        self.cells: list[str] = list(cells or [])  # the tabs of the layout: those named, then those heard
        self.buslogs: dict[str, BusLog] = {}
        self.scenes: dict[str, Any] = {}
        self.out = Path(out_dir)
        self.rrd = self.out / "bench.rrd"
        self.serve_opts = serve
        self.max_log_bytes = max_log_bytes
        self.server: RerunServer | None = None
        self.page: ViewerPage | None = None
        self.phone_url: str | None = None  # the served viewer with the phone layout
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue[Record | None] = queue.SimpleQueue()
        self._lag_ms: deque[float] = deque(maxlen=LAG_WINDOW)
        self.undecodable = 0
        self.write_errors = 0
        self.draw_errors = 0
        self._renderer: threading.Thread | None = None

    @property
    def _camera(self) -> bool:
        """A camera on this bench (a fleet's twin: on this host's bench config) gets the camera's panels."""
        return "camera" in self.config.services

    # ----------------------------------------------------------------- lifecycle
    def open(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        self._closed = False
        if self.serve_opts is not None:
            self.server = RerunServer(self.serve_opts, self.out / "rerun-server.log")
            self.page = ViewerPage(self.serve_opts, self.server.assets_url)
            self._serve_phone_layout()
        grpc = self.server.grpc_url if self.server else None
        if self.fleet:
            from .overview import Overview

            self.rec = open_recording("fleet", self.rrd, grpc, self.cells, camera=self._camera)
            self.overview = Overview(self.rec)
        else:
            self.rec = open_recording(self.config.cell, self.rrd, grpc, camera=self._camera)
            self.scenes[self.config.cell] = make_scene(self.rec, self.config)
            self.buslogs[self.config.cell] = BusLog(self.out / "buslog", self.config.cell, self.max_log_bytes)
        self._renderer = threading.Thread(target=self._render, name="twin-render", daemon=True)
        self._renderer.start()

    def _serve_phone_layout(self) -> None:
        """The phone's layout served beside the viewer (again when a fleet's tabs change), and the page that
        opens the stream with it."""
        from .scene import blueprint

        assert self.page is not None
        path = self.out / "phone.rbl"
        blueprint(sorted(self.cells) if self.fleet else None, live=True, camera=self._camera,
                  phone=True).save("rainbot", str(path))
        self.phone_url = self.page.put("phone", path.read_bytes())

    def on_bus(self, session: zenoh.Session) -> None:
        watched = f"{PREFIX}/*/**" if self.fleet else self.keys.everything
        self._declared.append(session.declare_subscriber(watched, self._on_sample))

    def start(self) -> None:
        super().start()
        if self.server is not None:
            print(f"twin: open {self.page.url}\n      (on a phone: {self.phone_url})\n"
                  f"      (a native viewer: rerun {self.server.grpc_url})", flush=True)
        print(f"twin: recording {self.rrd}; bus log in {self.out / 'buslog'}", flush=True)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            for log in self.buslogs.values():
                log.close()
        self._queue.put(None)
        if self._renderer is not None:
            self._renderer.join(timeout=10)
        self.rec.flush()
        self.rec.disconnect()
        if self.page is not None:
            self.page.close()
        if self.server is not None:
            self.server.close()

    def state_data(self) -> dict[str, Any]:
        lag = sorted(self._lag_ms)
        pct = (lambda q: round(lag[min(len(lag) - 1, int(q * len(lag)))], 2)) if lag else (lambda q: None)
        logs = list(self.buslogs.values())
        return {"log": str(logs[0].path) if len(logs) == 1 else str(self.out / "buslog"),
                "log_records": sum(x.records for x in logs), "log_bytes": sum(x.bytes for x in logs),
                "cells": sorted(list(self.scenes)), "rrd": str(self.rrd),
                "url": self.page.url if self.page else None, "phone_url": self.phone_url,
                "grpc": self.server.grpc_url if self.server else None,
                "unknown": sum(sc.unknown for sc in list(self.scenes.values())),
                "undecodable": self.undecodable, "write_errors": self.write_errors,
                "draw_errors": self.draw_errors,
                "queued": self._queue.qsize(), "draw_lag_ms": {"p50": pct(0.5), "p99": pct(0.99)}}

    # ----------------------------------------------------------------- the log (Zenoh's thread)
    def _on_sample(self, sample: zenoh.Sample) -> None:
        ts = sample.timestamp
        rec = Record(str(sample.key_expr), str(ts) if ts is not None else None, time.time_ns(),
                     str(sample.encoding), sample.payload.to_bytes())
        cell = rec.key.split("/")[1]
        if self.wanted and cell not in self.wanted:
            return
        with self._lock:
            if self._closed:
                return
            log = self.buslogs.get(cell)
            if log is None:
                log = self.buslogs[cell] = BusLog(self.out / "buslog", cell, self.max_log_bytes)
            if rec.key.endswith("/run/state"):
                self._follow_run(log, rec)
            try:
                log.append(rec)
            except OSError:  # a full disk: counted and shown in the state; the drawing goes on
                self.write_errors += 1
        self._queue.put(rec)

    def _follow_run(self, log: BusLog, rec: Record) -> None:
        """A run's samples go in files named by its id (a new run starts a new file)."""
        try:
            run_id = m.raw_decode(rec.payload, rec.encoding)["data"]["run_id"]
        except (RainbotError, KeyError, TypeError):
            return
        if isinstance(run_id, str) and run_id:
            log.for_run(run_id)

    # ----------------------------------------------------------------- the drawing (its own thread)
    def _scene(self, cell: str) -> Any:
        """The cell's scene (a fleet's: made when the cell is first heard, its tab added to the layout)."""
        scene = self.scenes.get(cell)
        if scene is None:
            from ...shared.clock import Clock
            from .scene import CellStream, Scene, blueprint

            gantry = GantryConfig.of(self.config)
            scene = self.scenes[cell] = Scene(CellStream(self.rec, cell), gantry.limits, None, Clock.of(self.config),
                                              bed_axis=gantry.bed_axis)
            if cell not in self.cells:
                self.cells.append(cell)
                self.rec.send_blueprint(blueprint(sorted(self.cells), live=self.server is not None,
                                                  camera=self._camera))
                if self.server is not None:
                    self._serve_phone_layout()
        return scene

    def _render(self) -> None:
        from .gather import GATHER_S

        while True:
            try:
                rec = self._queue.get(timeout=GATHER_S)
            except queue.Empty:  # a quiet bus: what the scenes gathered goes out anyway
                self._flush_scenes()
                continue
            if rec is None:
                self._flush_scenes()
                return
            data = decoded(rec)
            if isinstance(data, dict) and "undecodable" in data:
                self.undecodable += 1
            try:
                cell = rec.key.split("/")[1]
                self._scene(cell).draw(rec.key, rec.t_ns, data)
                if self.fleet:
                    self.overview.draw(cell, rec.key, rec.t_ns, data)
            except Exception as exc:  # a drawing bug must not stop the drawing (the log has the sample)
                self.draw_errors += 1
                self.fault = f"drawing failed on {rec.key}: {exc}"
            if rec.key.endswith("/gantry/state") and rec.zenoh_ts:
                self._lag_ms.append((time.time_ns() - rec.t_ns) / 1e6)

    def _flush_scenes(self) -> None:
        for scene in list(self.scenes.values()):
            try:
                scene.flush()
            except Exception as exc:  # as a drawing's: counted, and the drawing goes on
                self.draw_errors += 1
                self.fault = f"drawing failed: {exc}"
