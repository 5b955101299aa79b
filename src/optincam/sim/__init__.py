"""The scene simulator, modelled on the paper's experiment (Sec. V-B).

A trapezoidal walking area in front of a webcam and a UWB anchor; 8-23 people walking
between random waypoints with pauses and mutual avoidance; 1-5 of them carrying a tag in
a trouser pocket. The anchor reads each tag at about 5 Hz, in NLoS whenever a body (the
carrier's own included) blocks the path; the camera sees the people at 10 fps, and a
simulated detector reports person and head boxes with noise, misses and false positives.

    from optincam.sim import SceneConfig, simulate, simulate_calibration_walk, make_layout
    cfg = SceneConfig(n_people=12, n_tags=2, duration_s=60.0)
    layout = make_layout(cfg, rng)
    scene = simulate(cfg, rng, layout=layout)
    walk = simulate_calibration_walk(cfg, rng, seconds=20.0, layout=layout)
    scene.write("rec"); walk.write("rec/calibration_walk")
"""

from optincam.sim.camera_model import DetectionSimParams
from optincam.sim.crowd import CrowdParams
from optincam.sim.layout import Area, Layout
from optincam.sim.render import render_video
from optincam.sim.scene import (
    People,
    Scene,
    SceneConfig,
    TagTruth,
    make_layout,
    simulate,
    simulate_calibration_walk,
)
from optincam.sim.uwb_model import UwbSimParams

__all__ = [
    "Area",
    "CrowdParams",
    "DetectionSimParams",
    "Layout",
    "People",
    "Scene",
    "SceneConfig",
    "TagTruth",
    "UwbSimParams",
    "make_layout",
    "render_video",
    "simulate",
    "simulate_calibration_walk",
]
