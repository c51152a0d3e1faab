"""Where a marker is: ArUco detection, the lens undone, and the image mapped to printer X/Y.

Calibration (`solve`) fits the camera's pose to the deck markers (solvePnP on their corners, the lens
known), which gives the deck plane's homography (image -> X/Y at Z = 0) and the camera's centre. A marker
at height z above the deck (the carriage's) is then found exactly, as a pinhole camera sees it: its ray
meets the deck at P0 = H p, and the point at height z on that ray is C + (P0 - C) (Cz - z) / Cz.

Marker convention (the simulator draws them so; place real ones so): a marker lies flat, its top edge
toward +Y, so its corners TL, TR, BR, BL are at (x - s/2, y + s/2), (x + s/2, y + s/2), (x + s/2, y - s/2),
(x - s/2, y - s/2).
"""

from __future__ import annotations

import cv2
import numpy as np

from ...shared.errors import BadInput, DeviceError
from .config import Calibration, Charuco, DeckMarker, Lens


def camera_matrix(lens: Lens) -> np.ndarray:
    return np.array([[lens.fx, 0.0, lens.cx], [0.0, lens.fy, lens.cy], [0.0, 0.0, 1.0]])


def distortion(lens: Lens) -> np.ndarray:
    """OpenCV's order: k1, k2, p1, p2, k3."""
    return np.array([lens.k1, lens.k2, lens.p1, lens.p2, lens.k3])


def charuco_board(board: Charuco) -> cv2.aruco.CharucoBoard:
    return cv2.aruco.CharucoBoard((board.squares_x, board.squares_y), board.square_mm, board.marker_mm,
                                  dictionary(board.dictionary))


class BoardViews:
    """Views of the ChArUco board gathered for a lens calibration: each kept only when enough corners are
    seen and the board has moved since the last one kept (the same view twice teaches nothing)."""

    MIN_CORNERS = 12
    MIN_SHIFT_PX = 15.0

    def __init__(self, board: Charuco) -> None:
        self.board = charuco_board(board)
        self._det = cv2.aruco.CharucoDetector(self.board)
        self.views: list[tuple[np.ndarray, np.ndarray]] = []  # (object points, image points) per view
        self._last: dict[int, np.ndarray] = {}
        self.size: tuple[int, int] | None = None

    def offer(self, image: np.ndarray) -> bool:
        """Detect the board in a frame (distorted pixels, as calibration needs); True if the view was kept."""
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners, ids, _, _ = self._det.detectBoard(gray)
        if ids is None or len(ids) < self.MIN_CORNERS:
            return False
        now = {int(i): c.ravel() for i, c in zip(ids.ravel(), corners, strict=True)}
        common = set(now) & set(self._last)
        if common and np.mean([np.linalg.norm(now[i] - self._last[i]) for i in common]) < self.MIN_SHIFT_PX:
            return False
        obj, img = self.board.matchImagePoints(corners, ids)
        self.views.append((obj, img))
        self._last, self.size = now, (gray.shape[1], gray.shape[0])
        return True

    def solve(self, max_rms_px: float = 1.0) -> Lens:
        """OpenCV's calibration over the views kept: the lens, its five distortion coefficients, its error."""
        if len(self.views) < 5 or self.size is None:
            raise DeviceError(f"lens calibration: {len(self.views)} views of the board kept, 5 at least are needed "
                              "(hold it at different places, heights and tilts)", code="views")
        rms, k, dist, _, _ = cv2.calibrateCamera([v[0] for v in self.views], [v[1] for v in self.views],
                                                 self.size, None, None)
        if rms > max_rms_px:
            raise DeviceError(f"lens calibration: reprojection error {rms:.2f} px, more than {max_rms_px:g} px "
                              "(a bent board, motion blur, or a wrong square size)", code="lens")
        d = dist.ravel()
        return Lens(fx=float(k[0, 0]), fy=float(k[1, 1]), cx=float(k[0, 2]), cy=float(k[1, 2]), k1=float(d[0]),
                    k2=float(d[1]), p1=float(d[2]), p2=float(d[3]), k3=float(d[4]), width=self.size[0],
                    height=self.size[1], rms_px=float(rms))


def marker_corners(x: float, y: float, z: float, side: float) -> np.ndarray:
    """The four corners (TL, TR, BR, BL) of a flat marker centred at (x, y, z): 4x3, mm."""
    h = side / 2
    return np.array([[x - h, y + h, z], [x + h, y + h, z], [x + h, y - h, z], [x - h, y - h, z]], dtype=np.float64)


def dictionary(name: str) -> cv2.aruco.Dictionary:
    code = getattr(cv2.aruco, name, None)
    if not isinstance(code, int) or not name.startswith("DICT_"):
        raise BadInput(f"camera.dictionary: {name!r} is not an OpenCV ArUco dictionary (e.g. DICT_4X4_50)",
                       field="camera.dictionary")
    return cv2.aruco.getPredefinedDictionary(code)


class Detector:
    """ArUco markers in a frame, their corners refined to a fraction of a pixel and the lens undone."""

    def __init__(self, dictionary_name: str, lens: Lens) -> None:
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._det = cv2.aruco.ArucoDetector(dictionary(dictionary_name), params)
        self.k, self.dist = camera_matrix(lens), distortion(lens)

    def __call__(self, image: np.ndarray) -> dict[int, np.ndarray]:
        """{marker id: its 4 corners (TL, TR, BR, BL) in undistorted pixels, 4x2}."""
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners, ids, _ = self._det.detectMarkers(gray)
        if ids is None:
            return {}
        out: dict[int, np.ndarray] = {}
        for c, i in zip(corners, ids.ravel(), strict=True):
            und = cv2.undistortPoints(c.reshape(-1, 1, 2).astype(np.float64), self.k, self.dist, P=self.k)
            out[int(i)] = und.reshape(4, 2)
        return out


def centre(corners: np.ndarray) -> np.ndarray:
    """A square's centre in the image: where its diagonals cross (the perspective-true centre)."""
    p0, p1, p2, p3 = corners
    d1, d2 = p2 - p0, p3 - p1
    a = np.array([d1, -d2]).T
    try:
        s, _ = np.linalg.solve(a, p1 - p0)
    except np.linalg.LinAlgError:
        return corners.mean(axis=0)
    return p0 + s * d1


def to_deck(h: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Image point(s) (undistorted) -> X/Y on the deck plane (Z = 0)."""
    pts = cv2.perspectiveTransform(np.asarray(px, dtype=np.float64).reshape(-1, 1, 2), h)
    return pts.reshape(-1, 2)


def locate(cal: Calibration, px: np.ndarray, z: float) -> np.ndarray:
    """The X/Y of the point at height `z` (mm above the deck) seen at undistorted pixel `px`."""
    c = np.asarray(cal.camera_mm)
    p0 = to_deck(np.asarray(cal.homography), px)[0]
    return c[:2] + (p0 - c[:2]) * (c[2] - z) / c[2]


def deck_map(lens: Lens, rvec: np.ndarray, tvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For a camera at pose (rvec, tvec), world -> camera: the deck plane's homography (undistorted image ->
    X/Y at Z = 0) and the camera's centre in printer coordinates."""
    r, _ = cv2.Rodrigues(rvec)
    t = np.asarray(tvec, dtype=np.float64).ravel()
    h = np.linalg.inv(camera_matrix(lens) @ np.column_stack([r[:, 0], r[:, 1], t]))
    return h / h[2, 2], -r.T @ t


def solve(seen: dict[int, np.ndarray], markers: list[DeckMarker], side: float, lens: Lens,
          max_residual_mm: float = float("inf")) -> Calibration:
    """The calibration from the deck markers seen (undistorted corners); at least four are needed, and they
    must fit within `max_residual_mm` RMS: a worse fit means a wrong lens or misplaced markers, and every
    position measured with it would be off by as much."""
    known = {m.id: m for m in markers}
    used = sorted(i for i in seen if i in known)
    if len(used) < 4:
        missing = sorted(set(known) - set(seen))
        raise DeviceError(f"calibration needs at least 4 deck markers in view; saw {len(used)} "
                          f"(ids {used}; not seen: {missing})", code="markers")
    obj = np.vstack([marker_corners(known[i].x, known[i].y, known[i].z, side) for i in used])
    img = np.vstack([seen[i] for i in used])
    k = camera_matrix(lens)
    ok, rvec, tvec = cv2.solvePnP(obj, img, k, None, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise DeviceError("calibration: the camera's pose could not be solved from the deck markers", code="pose")
    h, cam = deck_map(lens, rvec, tvec)
    if cam[2] <= 0:
        raise DeviceError("calibration: the solved camera is below the deck (markers misplaced?)", code="pose")
    cal = Calibration(homography=h.tolist(), camera_mm=(float(cam[0]), float(cam[1]), float(cam[2])),
                      residual_mm=0.0, markers=len(used))
    fit = np.array([locate(cal, centre(seen[i]), known[i].z) for i in used])
    truth = np.array([[known[i].x, known[i].y] for i in used])
    residual = float(np.sqrt(np.mean(np.sum((fit - truth) ** 2, axis=1))))
    if residual > max_residual_mm:
        raise DeviceError(f"calibration: the deck markers fit to {residual:.2f} mm RMS, more than "
                          f"{max_residual_mm:g} mm (half of camera.fault_mm): the lens (camera.lens: fx "
                          f"{lens.fx:g}, fy {lens.fy:g}, k1 {lens.k1:g}) or the markers' positions are wrong",
                          code="residual")
    return cal.model_copy(update={"residual_mm": residual})
