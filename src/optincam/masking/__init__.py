"""The opt-in video (paper Sec. III-D): backgrounds, compositing, debug views.

Entry points: :func:`render_masked`, :class:`BoxMasker`, :func:`video_background`,
:class:`RunningMedianBackground`, :func:`render_debug`, :func:`plot_birdseye`.
"""

from optincam.masking.background import (
    RunningMedianBackground,
    load_background,
    median_background,
    video_background,
)
from optincam.masking.birdseye import plot_birdseye
from optincam.masking.debug import render_debug
from optincam.masking.masker import BoxMasker, Masker, render_masked

__all__ = [
    "BoxMasker",
    "Masker",
    "RunningMedianBackground",
    "load_background",
    "median_background",
    "plot_birdseye",
    "render_debug",
    "render_masked",
    "video_background",
]
