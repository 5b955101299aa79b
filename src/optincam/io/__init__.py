"""Readers and writers of the files in the interface spec, as validated columnar types."""

from optincam.io.errors import InputFileError
from optincam.io.tables import (
    Detections,
    Frames,
    GroundTruth,
    Identities,
    TagTracks,
    Tracklets,
    UwbReadings,
)

__all__ = [
    "Detections",
    "Frames",
    "GroundTruth",
    "Identities",
    "InputFileError",
    "TagTracks",
    "Tracklets",
    "UwbReadings",
]
