"""The camera service: every frame read, the carriage marker found and mapped to printer X/Y, published
beside the gantry's own position; a mismatch at rest (a skipped step, a crash, a slipped belt) is a fault
that pauses a run.

The camera never stops the service: no camera, unreadable frames or a marker out of view are said in the
state (`camera`, `marker_seen`) and retried. Only a bench that requires the camera (`[camera] required`)
has a run paused by its loss.
"""

from __future__ import annotations

import logging
import os
import statistics
import threading
import time
from collections import deque
from typing import Any

import cv2
import numpy as np
import zenoh
from pydantic import Field

from ...shared import messages as m
from ...shared.config import BenchConfig
from ...shared.errors import DeviceError, RainbotError
from ...shared.identity import received
from ...shared.service import Context, Service, command
from .config import CameraConfig
from .geometry import BoardViews, Detector, centre, locate, solve

log = logging.getLogger("rainbot.camera")

REST_WINDOW = 5  # at-rest measurements whose median decides a fault (one noisy frame decides nothing)
LOST_AFTER_S = 2.0  # a required camera (or its marker, at rest) gone this long pauses a run
REOPEN_S = 1.0


class Calibrate(m.Args):
    frames: int = Field(10, ge=1, le=200, description="frames averaged (the corners' noise averages out)")


class CalibrateLens(m.Args):
    views: int = Field(15, ge=5, le=60, description="views of the ChArUco board to gather")
    timeout_s: float = Field(300.0, gt=0, le=3600, description="how long to wait for them (wall seconds)")


NO_LENS = "no lens calibration ([camera] lens): run `rainbot-svc camera calibrate-lens` with the ChArUco board"


class CameraService(Service):
    name = "camera"
    actuator = False
    min_state_hz = 1.0

    def __init__(self, config: BenchConfig) -> None:
        super().__init__(config)
        self.cfg = CameraConfig.of(config)
        self.calibration = self.cfg.calibration
        self.detect = Detector(self.cfg.dictionary, self.cfg.lens) if self.cfg.lens else None
        self._board: BoardViews | None = None  # a lens calibration gathering views of the ChArUco board
        self._board_done = threading.Event()
        self._board_wanted = 0
        self.camera = "not opened yet"  # what the source is doing, in words ("ok" when frames come)
        self.frames = 0
        self.fps = 0.0
        self.last: m.CameraPosition | None = None
        self._gantry: tuple[tuple[float, float, float], bool, float] | None = None  # position, moving, since
        self._rest: deque[float] = deque(maxlen=REST_WINDOW)
        self._lost_since: float | None = None
        self._said_lost = False
        self._seen: dict[int, list[np.ndarray]] = {}
        self._collect = 0
        self._collected = threading.Event()
        self._reader: threading.Thread | None = None
        self._halt = threading.Event()

    # ----------------------------------------------------------------- lifecycle
    def open(self) -> None:
        os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")  # a missing camera is said in the state, once
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
        self._reader = threading.Thread(target=self._read_frames, name="camera-frames", daemon=True)
        self._reader.start()

    def start(self) -> None:
        super().start()
        assert self.session is not None
        self._declared.append(self.session.declare_subscriber(self.keys.state("gantry"), self._on_gantry))

    def close(self) -> None:
        self._halt.set()
        if self._reader is not None:
            self._reader.join(timeout=5)

    def state_data(self) -> dict[str, Any]:
        last = self.last
        return {"source": self.cfg.source, "camera": self.camera, "frames": self.frames, "fps": round(self.fps, 2),
                "calibrated": self.calibration is not None,
                "calibration_residual_mm": self.calibration.residual_mm if self.calibration else None,
                "marker_seen": bool(last and last.marker_seen), "measured": last.measured if last else None,
                "commanded": last.commanded if last else None, "residual_mm": last.residual_mm if last else None,
                "at_rest": bool(last and last.at_rest), "required": self.cfg.required,
                "lens": "calibrated" if self.cfg.lens else NO_LENS,
                "lens_views": len(self._board.views) if self._board else None}

    # ----------------------------------------------------------------- the gantry's side
    def _on_gantry(self, sample: zenoh.Sample) -> None:
        try:
            got = received(sample.key_expr, sample.payload.to_bytes(), m.State, str(sample.encoding))
            if got is None:
                return  # forged: the last good state stands
            st = got[1]
            pos = tuple(float(v) for v in st.data["position"][:3])
            moving = bool(st.data.get("moving"))
        except (RainbotError, KeyError, TypeError, ValueError):
            return  # not a gantry state we can use: the last good one stands
        prev = self._gantry
        since = prev[2] if prev and prev[0] == pos and prev[1] == moving and not moving else time.monotonic()
        self._gantry = (pos, moving, since)  # type: ignore[assignment]

    def _commanded(self) -> tuple[tuple[float, float, float] | None, bool]:
        g = self._gantry
        if g is None:
            return None, False
        pos, moving, since = g
        return pos, (not moving) and time.monotonic() - since >= self.cfg.settle_s

    # ----------------------------------------------------------------- frames
    def _open_source(self) -> cv2.VideoCapture | None:
        src = self.cfg.source
        cap = cv2.VideoCapture(int(src) if src.isdigit() else src)
        if not cap.isOpened():
            cap.release()
            self._set_camera(f"no camera at {src}: retrying every {REOPEN_S:g} s")
            return None
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.cfg.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.cfg.height)
        return cap

    def _set_camera(self, what: str) -> None:
        if what != self.camera:
            self.camera = what
            if what != "ok":
                log.warning("camera: %s", what)
            self.ask_publish()

    def _read_frames(self) -> None:
        cap: cv2.VideoCapture | None = None
        failures, last_jpeg, t_fps, n_fps = 0, 0.0, time.monotonic(), 0
        while not self._halt.is_set():
            if cap is None:
                cap = self._open_source()
                if cap is None:
                    self._lost()
                    self._halt.wait(REOPEN_S)
                    continue
            ok, frame = cap.read()
            if not ok or frame is None or frame.size == 0:
                failures += 1
                if failures >= 3:  # a stream that stopped, or frames that do not decode: open it again
                    self._set_camera(f"unreadable frames from {self.cfg.source}: reopening")
                    cap.release()
                    cap = None
                    self._lost()
                continue
            failures = 0
            if frame.shape[:2] != (self.cfg.height, self.cfg.width):  # the lens is calibrated for one size
                self._set_camera(f"frames are {frame.shape[1]}x{frame.shape[0]}, camera.width x height say "
                                 f"{self.cfg.width}x{self.cfg.height} (the lens is calibrated at that size): "
                                 "not measuring")
                self._lost()
                continue
            self._set_camera("ok")
            self.frames += 1
            n_fps += 1
            now = time.monotonic()
            if now - t_fps >= 2.0:
                self.fps, t_fps, n_fps = n_fps / (now - t_fps), now, 0
            try:
                self._measure(frame)
            except Exception:  # a bad frame must not end the reading
                log.exception("camera: a frame could not be measured")
            if now - last_jpeg >= 1.0 / self.cfg.frame_hz:
                last_jpeg = now
                self._put_jpeg(frame)
        if cap is not None:
            cap.release()

    def _put_jpeg(self, frame: np.ndarray) -> None:
        ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
        if ok and self.session is not None:
            self.session.put(self.keys.camera_frame(), buf.tobytes(), encoding="image/jpeg")

    def _measure(self, frame: np.ndarray) -> None:
        board = self._board
        if board is not None:  # a lens calibration: the board's views, in the frame's own (distorted) pixels
            if board.offer(frame):
                self.ask_publish()
            if len(board.views) >= self._board_wanted:
                self._board_done.set()
        if self.detect is None:
            return  # no lens: nothing measured (state says so)
        seen = self.detect(frame)
        if self._collect > 0:  # a calibration is gathering deck markers
            for i, c in seen.items():
                self._seen.setdefault(i, []).append(c)
            self._collect -= 1
            if self._collect == 0:
                self._collected.set()
        commanded, at_rest = self._commanded()
        corners = seen.get(self.cfg.carriage_marker)
        measured = residual = None
        if corners is not None and self.calibration is not None and commanded is not None:
            xy = self._where(self.calibration, corners, seen, commanded[2])
            if xy is not None:
                measured = (round(float(xy[0]), 3), round(float(xy[1]), 3))
                residual = round(float(np.hypot(xy[0] - commanded[0], xy[1] - commanded[1])), 3)
        pos = m.CameraPosition(frame=self.frames, marker_seen=corners is not None, measured=measured,
                               commanded=commanded, residual_mm=residual, at_rest=at_rest)
        self.last = pos
        if self.session is not None:
            self.session.put(self.keys.camera_position(), m.encode(pos), encoding=m.MSGPACK)
        self._judge(pos)

    def _where(self, cal, corners: np.ndarray, seen: dict[int, np.ndarray], z: float) -> np.ndarray | None:
        """The tool's X/Y in printer coordinates. On the bed, the carriage marker says both; on the frame, it
        says X, and the bed's markers say Y: how far they moved since calibration is how far the bed did."""
        cfg = self.cfg
        off = np.asarray(cfg.carriage_marker_offset_mm)
        xy = locate(cal, centre(corners), z + cfg.carriage_marker_z_mm) - off
        if cfg.mount == "bed" or cal.bed_y is None:
            return xy
        known = {mk.id: mk for mk in cfg.deck_markers}
        shifts = [known[i].y - locate(cal, centre(c), known[i].z)[1] for i, c in seen.items() if i in known]
        if not shifts:
            return None  # no bed marker in view: Y cannot be told
        return np.array([xy[0], cal.bed_y + float(np.median(shifts))])

    # ----------------------------------------------------------------- faults
    def _judge(self, pos: m.CameraPosition) -> None:
        if not pos.at_rest:
            self._rest.clear()
            return
        if pos.residual_mm is None:
            if not pos.marker_seen:
                self._lost()
            return
        self._lost_since, self._said_lost = None, False
        self._rest.append(pos.residual_mm)
        if len(self._rest) < REST_WINDOW:
            return
        median = statistics.median(self._rest)
        if median > self.cfg.fault_mm and self.fault is None:
            self.fault = (f"the carriage is {median:.1f} mm from where the gantry says it is (limit "
                          f"{self.cfg.fault_mm:g} mm): a skipped step, a crash or a slipped belt; check, then re-home")
            self.emit("fault", {"kind": "position_mismatch", "message": self.fault, "residual_mm": median,
                                "measured": pos.measured, "commanded": pos.commanded, "stops_run": True})
            self.ask_publish()
        elif median <= self.cfg.fault_mm and self.fault is not None and "mm from where" in self.fault:
            self.fault = None
            self.emit("fault_cleared", {"kind": "position_mismatch", "residual_mm": median})
            self.ask_publish()

    def _lost(self) -> None:
        """No camera, or no marker at rest: said in the state; a required camera pauses the run once."""
        now = time.monotonic()
        if self._lost_since is None:
            self._lost_since = now
        if self.cfg.required and not self._said_lost and now - self._lost_since >= LOST_AFTER_S:
            self._said_lost = True
            why = self.camera if self.camera != "ok" else "the carriage marker is not in view"
            self.emit("fault", {"kind": "camera_lost", "message": f"the required camera: {why}", "stops_run": True})

    # ----------------------------------------------------------------- commands
    @command("calibrate", Calibrate, motion=False)
    def calibrate(self, args: Calibrate, ctx: Context) -> dict[str, Any]:
        """Fit image -> printer X/Y to the deck markers (averaged over `frames`); used at once, and returned
        for `rainbot-svc camera calibrate` to save into the bench config."""
        if not self.cfg.deck_markers:
            raise DeviceError("calibration needs [[camera.deck_markers]] (id, x, y, z of each marker placed)",
                              code="markers")
        if self.cfg.lens is None:
            raise DeviceError(f"calibration: {NO_LENS}", code="no_lens")
        if self.camera != "ok":
            raise DeviceError(f"calibration: the camera is not delivering frames ({self.camera})", code="no_frames")
        self._seen, self._collected = {}, threading.Event()
        self._collect = args.frames
        if not self._collected.wait(timeout=10 + args.frames / max(self.fps, 1.0)):
            self._collect = 0
            raise DeviceError(f"calibration: no frames from the camera ({self.camera})", code="no_frames")
        seen = {i: np.mean(v, axis=0) for i, v in self._seen.items()}
        bed_y = None
        if self.cfg.mount == "frame":  # the bed's markers lie where they are now: note where the bed is
            commanded, at_rest = self._commanded()
            if commanded is None or not at_rest:
                raise DeviceError("calibration: a camera on the frame sees the bed's markers where the bed is; "
                                  "home the gantry and let it rest first", code="bed_position")
            bed_y = commanded[1]
        cal = solve(seen, self.cfg.deck_markers, self.cfg.marker_mm, self.cfg.lens, self.cfg.fault_mm / 2)
        cal = cal.model_copy(update={"bed_y": bed_y})
        self.calibration = cal
        self._rest.clear()
        self.ask_publish()
        ctx.emit("calibrated", residual_mm=cal.residual_mm, markers=cal.markers)
        return cal.model_dump(mode="json")

    @command("calibrate_lens", CalibrateLens, motion=False)
    def calibrate_lens(self, args: CalibrateLens, ctx: Context) -> dict[str, Any]:
        """Measure the lens from views of the ChArUco board held under the camera (moved between views: other
        places, heights, tilts); used at once, and returned for `rainbot-svc camera calibrate-lens` to save.
        The deck calibration made with the old lens no longer holds: fit it again."""
        if self.camera != "ok":
            raise DeviceError(f"lens calibration: the camera is not delivering frames ({self.camera})",
                              code="no_frames")
        self._board_wanted, self._board_done = args.views, threading.Event()
        self._board = BoardViews(self.cfg.charuco)
        try:
            deadline = time.monotonic() + args.timeout_s
            while not self._board_done.wait(0.2):
                self.check_abort()
                if time.monotonic() > deadline:
                    raise DeviceError(f"lens calibration: {len(self._board.views)} of {args.views} views of the "
                                      f"board in {args.timeout_s:g} s (is the {self.cfg.charuco.squares_x}x"
                                      f"{self.cfg.charuco.squares_y} board, {self.cfg.charuco.dictionary}, in view?)",
                                      code="views")
            lens = self._board.solve()
        finally:
            self._board = None
        self.cfg.lens, self.detect = lens, Detector(self.cfg.dictionary, lens)
        self.calibration = None
        self._rest.clear()
        self.ask_publish()
        ctx.emit("lens_calibrated", rms_px=lens.rms_px, views=args.views)
        return lens.model_dump(mode="json")
