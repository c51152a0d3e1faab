"""The camera's [camera] section of the bench config: where frames come from, the lens, the markers, and the
calibration `rainbot-svc camera calibrate` writes."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, model_validator

from ...shared.config import Section
from ...shared.model import Model


class DeckMarker(Model):
    """A calibration marker lying flat at a known place: its ArUco id, its centre in printer X/Y and its height
    above the deck (mm). Markers at two heights (some on a block) pin down where the camera is; markers on
    the deck alone leave its centre uncertain by millimetres (a shift and a tilt look alike)."""

    id: int = Field(ge=0, le=49)
    x: float
    y: float
    z: float = Field(0.0, ge=0)


class Lens(Model):
    """The webcam's intrinsics, pixels: what `rainbot-svc camera calibrate-lens` measures from a ChArUco board
    (OpenCV's calibration, its five distortion coefficients kept), at the frame size it was measured at."""

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    k1: float = 0.0  # radial distortion
    k2: float = 0.0
    p1: float = 0.0  # tangential
    p2: float = 0.0
    k3: float = 0.0
    width: int | None = Field(None, ge=1)  # the frames it was calibrated on
    height: int | None = Field(None, ge=1)
    rms_px: float | None = Field(None, ge=0)  # the calibration's reprojection error


class Charuco(Model):
    """The ChArUco board `calibrate-lens` looks for (print it flat; measure a square): OpenCV's CharucoBoard.
    Its markers come from another dictionary than the deck's, so neither is mistaken for the other."""

    squares_x: int = Field(7, ge=3, le=20)
    squares_y: int = Field(5, ge=3, le=20)
    square_mm: float = Field(30.0, gt=0)
    marker_mm: float = Field(22.0, gt=0)
    dictionary: str = "DICT_5X5_100"

    @model_validator(mode="after")
    def _fits(self) -> Charuco:
        if self.marker_mm >= self.square_mm:
            raise ValueError("marker_mm: each marker must be smaller than its square")
        return self


class Calibration(Model):
    """Image to printer X/Y: the deck plane's homography, the camera's centre (for a marker above the deck),
    and how well the deck markers fit (RMS, mm)."""

    homography: list[list[float]] = Field(min_length=3, max_length=3)
    camera_mm: tuple[float, float, float]
    residual_mm: float = Field(ge=0)
    markers: int = Field(ge=4)
    # A camera on the frame: the printer's Y (the bed's position) when it was calibrated; the map is of the
    # bed's markers as they lay then. None: a camera on the bed.
    bed_y: float | None = None

    @model_validator(mode="after")
    def _square(self) -> Calibration:
        if any(len(row) != 3 for row in self.homography):
            raise ValueError("homography must be 3x3")
        if self.camera_mm[2] <= 0:
            raise ValueError("camera_mm: the camera must be above the deck (z > 0)")
        return self


class CameraConfig(Section):
    SECTION: ClassVar[str] = "camera"

    # What OpenCV opens: a V4L2 device (/dev/video0 or its index), a video file, or an MJPEG-over-HTTP URL
    # (the simulated bench serves one).
    source: str = "/dev/video0"
    width: int = Field(640, ge=160, le=4096)
    height: int = Field(480, ge=120, le=4096)
    frame_hz: float = Field(2.0, gt=0, le=30)  # JPEG frames published (measurements: every frame read)
    jpeg_quality: int = Field(80, ge=10, le=100)
    lens: Lens | None = None  # None: not calibrated, nothing is measured (`rainbot-svc camera calibrate-lens`)
    charuco: Charuco = Charuco()
    dictionary: str = "DICT_4X4_50"
    marker_mm: float = Field(30.0, gt=0)  # the deck markers' side
    carriage_marker: int = Field(10, ge=0, le=49)
    carriage_marker_mm: float = Field(25.0, gt=0)
    carriage_marker_z_mm: float = 60.0  # the carriage marker's height above the toolhead's Z
    carriage_marker_offset_mm: tuple[float, float] = (0.0, 0.0)  # its centre's X/Y from the tool's
    # Where the camera is fixed. "frame": to the printer's frame, as on a Neptune 4 whose bed moves in Y
    # under a carriage that moves in X: X is the carriage marker's, Y the bed markers' displacement since
    # calibration. "bed": to the bed (it travels with the deck): the carriage marker gives X and Y.
    mount: Literal["frame", "bed"] = "frame"
    deck_markers: list[DeckMarker] = Field(default_factory=list)
    calibration: Calibration | None = None
    fault_mm: float = Field(2.0, gt=0)  # measured vs commanded, at rest, beyond this: a position fault
    settle_s: float = Field(0.3, ge=0)  # at rest: the gantry not moving for this long
    required: bool = False  # a run pauses when the camera (or the carriage marker) is lost

    @model_validator(mode="after")
    def _markers(self) -> CameraConfig:
        ids = [m.id for m in self.deck_markers]
        if len(set(ids)) != len(ids):
            raise ValueError("deck_markers: each marker id once")
        if self.carriage_marker in ids:
            raise ValueError("carriage_marker: must not be one of the deck markers' ids")
        lens = self.lens
        if lens is not None and lens.width is not None and (lens.width, lens.height) != (self.width, self.height):
            raise ValueError(f"lens: calibrated on {lens.width}x{lens.height} frames, camera.width x height are "
                             f"{self.width}x{self.height}: calibrate the lens again at this size")
        return self
