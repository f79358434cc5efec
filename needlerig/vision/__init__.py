"""needlerig.vision: camera frame sources, px <-> mm calibration, needle track and tip
detection, circle fit and drawing overlays. Image px: u right, v down; tissue mm: x along
the surface, y into the tissue (DESIGN.md)."""
from needlerig.vision.calibrate import CameraCalibration
from needlerig.vision.camera import (
    Frame,
    FrameSource,
    HttpSnapshotSource,
    ImageFolderSource,
    SimulatedSource,
    VideoCaptureSource,
    as_bgr,
    decode_image,
    open_source,
    read_image,
)
from needlerig.vision.circle import CircleFit, fit_circle, taubin
from needlerig.vision.needle import DetectorParams, NeedleDetection, NeedleDetector, detect_needle, to_gray
from needlerig.vision.overlay import OverlayStyle, draw_detection, draw_plan, draw_tips, tip_errors_mm

__all__ = [
    "CameraCalibration",
    "CircleFit",
    "DetectorParams",
    "Frame",
    "FrameSource",
    "HttpSnapshotSource",
    "ImageFolderSource",
    "NeedleDetection",
    "NeedleDetector",
    "OverlayStyle",
    "SimulatedSource",
    "VideoCaptureSource",
    "as_bgr",
    "decode_image",
    "detect_needle",
    "draw_detection",
    "draw_plan",
    "draw_tips",
    "fit_circle",
    "open_source",
    "read_image",
    "taubin",
    "tip_errors_mm",
    "to_gray",
]
