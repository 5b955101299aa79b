"""UWB tag tracking: the batched UKF, the multi-tag tracker and NLoS detectors.

``track_tags(readings, calibration, config, nlos) -> TagTracks`` is the stage's entry
point; :class:`TagTracker` is its causal, online form. NLoS detectors live in
:mod:`optincam.uwb.nlos` (imported on demand, not here).
"""

from optincam.uwb.tracker import (
    TagTracker,
    TrackingReport,
    UwbTrackerConfig,
    raw_inversion,
    track_tags,
    track_tags_with_report,
)

__all__ = [
    "TagTracker",
    "TrackingReport",
    "UwbTrackerConfig",
    "raw_inversion",
    "track_tags",
    "track_tags_with_report",
]
