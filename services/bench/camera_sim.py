"""The simulated webcam over the deck: frames of the deck's markers and the carriage's, as a pinhole camera
with a distorting lens sees them (blurred, noisy, JPEG), served as MJPEG over HTTP, which OpenCV opens
as it opens a network camera.

The carriage marker is drawn where the world's carriage truly is (the printer's position plus any injected
belt slip), so the camera service measures the truth, not what was commanded.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2
import numpy as np

from ..camera.config import CameraConfig, Lens
from ..camera.geometry import camera_matrix, charuco_board, dictionary, distortion, marker_corners

log = logging.getLogger("rainbot.bench.camera")

DECK_GREY = 150
BOUNDARY = b"rainbotframe"


def look_down(at: tuple[float, float, float], tilt_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """rvec, tvec of a camera at `at` looking straight down (image up = +Y), tilted about X by `tilt_deg`."""
    down = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    a = np.radians(tilt_deg)
    tilt = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    r = tilt @ down
    t = -r @ np.asarray(at, dtype=np.float64)
    rvec, _ = cv2.Rodrigues(r)
    return rvec, t


class CameraSim:
    """Renders frames on demand and serves them at `fps` to each HTTP client of /stream.mjpg."""

    def __init__(self, cfg: CameraConfig, carriage: Callable[[], tuple[float, float, float]], *,
                 at: tuple[float, float, float], tilt_deg: float, fps: float, port: int, seed: int = 0,
                 lens: Lens | None = None, mount: str = "bed") -> None:
        self.cfg, self.carriage, self.fps = cfg, carriage, fps
        self.mount = mount  # its true mount: "frame" (the bed moves in Y beneath it) or "bed"
        self.frame_y = at[1]  # on the frame: the carriage's Y in the camera's world (under the camera)
        self.rvec, self.tvec = look_down(at, tilt_deg)
        self.lens = lens or cfg.lens  # its own, true lens (the bench's camera_lens), not what [camera] believes
        self.k, self.dist = camera_matrix(self.lens), distortion(self.lens)
        self.rng = np.random.default_rng(seed)
        self._dict = dictionary(cfg.dictionary)
        self._sprites: dict[int, np.ndarray] = {}
        self.frames = 0
        self.dark = False  # a covered lens: frames keep coming, no marker in them
        # A ChArUco board held under the camera (lens calibration): its centre (x, y, z, mm) and its tilts
        # about X, Y and Z (degrees); None: not there.
        self.board_pose: tuple[float, float, float, float, float, float] | None = None
        self._board_image: np.ndarray | None = None
        self._rays: np.ndarray | None = None
        self.garbage = False  # a failing camera: its stream goes on, its frames do not decode
        sim = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:
                pass

            def do_GET(self) -> None:
                if self.path.split("?")[0] != "/stream.mjpg":
                    self.send_error(404, "the camera is at /stream.mjpg")
                    return
                self.send_response(200)
                self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY.decode()}")
                self.end_headers()
                sim._stream(self.wfile)

        self._server = ThreadingHTTPServer(("127.0.0.1", port), Handler)
        self._server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self._server.server_address[1]}/stream.mjpg"
        self._stop = threading.Event()
        threading.Thread(target=self._server.serve_forever, name="camera-sim", daemon=True).start()

    def close(self) -> None:
        self._stop.set()
        self._server.shutdown()
        self._server.server_close()

    def _stream(self, out) -> None:
        period = 1.0 / self.fps
        next_at = time.monotonic()
        while not self._stop.is_set():
            jpg = self.rng.bytes(5000) if self.garbage else self.jpeg()
            try:
                out.write(b"--" + BOUNDARY + b"\r\nContent-Type: image/jpeg\r\nContent-Length: "
                          + str(len(jpg)).encode() + b"\r\n\r\n" + jpg + b"\r\n")
                out.flush()
            except (BrokenPipeError, ConnectionResetError, OSError):
                return
            next_at += period
            self._stop.wait(max(0.0, next_at - time.monotonic()))

    # ----------------------------------------------------------------- rendering
    def _sprite(self, marker_id: int) -> np.ndarray:
        """The marker with a one-cell white margin (what printing it leaves around it), 8x8 cells."""
        if marker_id not in self._sprites:
            inner = cv2.aruco.generateImageMarker(self._dict, marker_id, 96)
            self._sprites[marker_id] = cv2.copyMakeBorder(inner, 16, 16, 16, 16, cv2.BORDER_CONSTANT, value=255)
        return self._sprites[marker_id]

    def _draw(self, frame: np.ndarray, marker_id: int, x: float, y: float, z: float, side: float) -> None:
        sprite = self._sprite(marker_id)
        margin = side * 16 / 96  # the white margin, in mm, around the black square
        world = marker_corners(x, y, z, side + 2 * margin)
        img, _ = cv2.projectPoints(world, self.rvec, self.tvec, self.k, self.dist)
        dst = img.reshape(4, 2).astype(np.float32)
        h, w = frame.shape
        x0, y0 = np.floor(dst.min(axis=0)).astype(int)
        x1, y1 = np.ceil(dst.max(axis=0)).astype(int) + 1
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if x1 <= x0 or y1 <= y0:
            return  # out of view
        n = sprite.shape[0] - 1
        src = np.array([[0, 0], [n, 0], [n, n], [0, n]], dtype=np.float32)
        m = cv2.getPerspectiveTransform(src, dst - np.array([x0, y0], dtype=np.float32))
        size = (x1 - x0, y1 - y0)
        patch = cv2.warpPerspective(sprite, m, size, flags=cv2.INTER_AREA, borderValue=0)
        mask = cv2.warpPerspective(np.full_like(sprite, 255), m, size, flags=cv2.INTER_AREA, borderValue=0)
        roi = frame[y0:y1, x0:x1].astype(np.float32)
        a = mask.astype(np.float32) / 255.0
        frame[y0:y1, x0:x1] = (roi * (1 - a) + patch.astype(np.float32) * a).astype(np.uint8)

    BOARD_PX_PER_MM = 6.0

    def _board(self, frame: np.ndarray) -> None:
        """The ChArUco board where `board_pose` holds it: each pixel's ray (through the true lens, distortion
        and all) met with the board's plane, and the board's printed image sampled there."""
        cfg, (x, y, z, ax, ay, az) = self.cfg.charuco, self.board_pose  # type: ignore[misc]
        ppmm = self.BOARD_PX_PER_MM
        w_mm, h_mm = cfg.squares_x * cfg.square_mm, cfg.squares_y * cfg.square_mm
        if self._board_image is None:
            self._board_image = charuco_board(cfg).generateImage((round(w_mm * ppmm), round(h_mm * ppmm)))
        h, w = frame.shape
        if self._rays is None:  # each pixel's ray in the camera's frame (undistorted, normalised)
            grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), axis=-1).reshape(-1, 1, 2).astype(np.float64)
            norm = cv2.undistortPoints(grid, self.k, self.dist).reshape(-1, 2)
            self._rays = np.column_stack([norm, np.ones(len(norm))])
        r_cam, _ = cv2.Rodrigues(self.rvec)
        centre_cam = -r_cam.T @ np.asarray(self.tvec, dtype=np.float64).ravel()
        dirs = self._rays @ r_cam  # world directions (rows): R^T d
        rot = cv2.Rodrigues(np.radians([ax, ay, az]))[0] @ np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
        origin = np.array([x, y, z]) - rot @ np.array([w_mm / 2, h_mm / 2, 0.0])  # the board's top-left corner
        normal = rot[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((origin - centre_cam) @ normal) / (dirs @ normal)
        local = ((centre_cam + dirs * s[:, None]) - origin) @ rot  # board coordinates, mm
        map_x = (local[:, 0] * ppmm).reshape(h, w).astype(np.float32)
        map_y = (local[:, 1] * ppmm).reshape(h, w).astype(np.float32)
        seen = cv2.remap(self._board_image, map_x, map_y, cv2.INTER_AREA, borderValue=DECK_GREY)
        inside = (s > 0).reshape(h, w) & (map_x >= 0) & (map_y >= 0) & (map_x < self._board_image.shape[1]) \
            & (map_y < self._board_image.shape[0])
        frame[inside] = seen[inside]

    def render(self) -> np.ndarray:
        cfg = self.cfg
        frame = np.full((cfg.height, cfg.width), DECK_GREY, dtype=np.uint8)
        if not self.dark:
            cx, cy, cz = self.carriage()  # the tool's true place on the deck
            # On the frame, the camera's world is the frame's: the bed (and every deck marker) is shifted by
            # where it has moved, the carriage stays at the same Y; on the bed, the deck is still.
            bed = cy - self.frame_y if self.mount == "frame" else 0.0
            for mk in cfg.deck_markers:
                self._draw(frame, mk.id, mk.x, mk.y - bed, mk.z, cfg.marker_mm)
            ox, oy = cfg.carriage_marker_offset_mm
            self._draw(frame, cfg.carriage_marker, cx + ox, cy - bed + oy, cz + cfg.carriage_marker_z_mm,
                       cfg.carriage_marker_mm)
            if self.board_pose is not None:
                self._board(frame)
        frame = cv2.GaussianBlur(frame, (0, 0), 0.8)
        noisy = frame.astype(np.int16) + self.rng.normal(0, 2.0, frame.shape).astype(np.int16)
        self.frames += 1
        return np.clip(noisy, 0, 255).astype(np.uint8)

    def jpeg(self) -> bytes:
        ok, buf = cv2.imencode(".jpg", self.render(), [cv2.IMWRITE_JPEG_QUALITY, 85])
        return buf.tobytes() if ok else b""
