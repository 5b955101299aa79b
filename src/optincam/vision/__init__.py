"""Camera-based tracking: detectors, head pairing, OC-SORT tracking, ground positions and
camera calibration.

Heavy dependencies (onnxruntime, trackers, OpenCV) load only when used.
"""

from optincam.vision.detectors import (
    Detector,
    SavedDetections,
    WholeBodyDetector,
    YoloxDetector,
    load_detector,
)
from optincam.vision.ground import GroundConfig, ground_positions
from optincam.vision.pairing import PairedPersons, PairingConfig, pair_heads
from optincam.vision.tracking import (
    PersonTracker,
    PersonTrackerConfig,
    detect_video,
    track_detections,
    track_people,
)

__all__ = [
    "Detector",
    "GroundConfig",
    "PairedPersons",
    "PairingConfig",
    "PersonTracker",
    "PersonTrackerConfig",
    "SavedDetections",
    "WholeBodyDetector",
    "YoloxDetector",
    "detect_video",
    "ground_positions",
    "load_detector",
    "pair_heads",
    "track_detections",
    "track_people",
]
