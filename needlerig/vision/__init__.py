"""needlerig.vision: camera frame sources, px <-> mm calibration (a homography, or a lens +
plane model from board poses), needle track and tip detection, bead (target) detection, the
phantom's edge, circle fit and drawing overlays. Image px: u right, v down; tissue mm: x along
the surface, y into the tissue (DESIGN.md)."""
from needlerig.vision.beads import Bead, BeadParams, detect_beads
from needlerig.vision.calibrate import CameraCalibration, load_calibration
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
from needlerig.vision.lens import BoardView, CameraModel, calibrate_camera, check_rms, find_board_corners
from needlerig.vision.needle import DetectorParams, NeedleDetection, NeedleDetector, detect_needle, to_gray
from needlerig.vision.overlay import OverlayStyle, draw_detection, draw_plan, draw_tips, tip_errors_mm
from needlerig.vision.surface import PortLine, detect_port_line

__all__ = [
    "Bead",
    "BeadParams",
    "BoardView",
    "CameraCalibration",
    "CameraModel",
    "CircleFit",
    "DetectorParams",
    "Frame",
    "FrameSource",
    "HttpSnapshotSource",
    "ImageFolderSource",
    "NeedleDetection",
    "NeedleDetector",
    "OverlayStyle",
    "PortLine",
    "SimulatedSource",
    "VideoCaptureSource",
    "as_bgr",
    "calibrate_camera",
    "check_rms",
    "decode_image",
    "detect_beads",
    "detect_needle",
    "detect_port_line",
    "draw_detection",
    "draw_plan",
    "draw_tips",
    "find_board_corners",
    "fit_circle",
    "load_calibration",
    "open_source",
    "read_image",
    "taubin",
    "tip_errors_mm",
    "to_gray",
]
