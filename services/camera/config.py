"""The camera's [camera] section of the bench config: where frames come from, the lens, the markers, and the
calibration `rainbot-svc camera calibrate` writes."""

from __future__ import annotations

from typing import ClassVar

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
    """The webcam's intrinsics (a one-off checkerboard calibration, or the maker's figures): pixels."""

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    k1: float = 0.0  # radial distortion
    k2: float = 0.0


class Calibration(Model):
    """Image to printer X/Y: the deck plane's homography, the camera's centre (for a marker above the deck),
    and how well the deck markers fit (RMS, mm)."""

    homography: list[list[float]] = Field(min_length=3, max_length=3)
    camera_mm: tuple[float, float, float]
    residual_mm: float = Field(ge=0)
    markers: int = Field(ge=4)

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
    lens: Lens = Lens(fx=800.0, fy=800.0, cx=320.0, cy=240.0)
    dictionary: str = "DICT_4X4_50"
    marker_mm: float = Field(30.0, gt=0)  # the deck markers' side
    carriage_marker: int = Field(10, ge=0, le=49)
    carriage_marker_mm: float = Field(25.0, gt=0)
    carriage_marker_z_mm: float = 60.0  # the carriage marker's height above the toolhead's Z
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
        return self
