"""The paper's system calibration (Sec. IV) from a walking demonstration.

:func:`calibrate` estimates the anchor pose, tag height and head width by RANSAC
(:mod:`~optincam.calibration.pose`), trains the NLoS detector on the RANSAC outliers and
tunes R_LoS / R_NLoS by CMA-ES (:mod:`~optincam.calibration.noise`);
:func:`calibrate_recording` does it for a recording folder and writes ``calibration.json``.
"""

from optincam.calibration.calibrate import (
    CalibrationConfig,
    CalibrationReport,
    calibrate,
    calibrate_recording,
)

__all__ = ["CalibrationConfig", "CalibrationReport", "calibrate", "calibrate_recording"]
