"""Camera and anchor models, frames and angles."""

from optincam.geometry.anchor import AnchorPose
from optincam.geometry.angles import angle_residual, circular_mean, wrap_angle
from optincam.geometry.camera import CameraModel

__all__ = ["AnchorPose", "CameraModel", "angle_residual", "circular_mean", "wrap_angle"]
