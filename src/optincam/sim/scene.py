"""The scene simulator: configuration, the simulated recording and its truth.

``simulate(config, rng)`` draws (or takes) a layout, people, their walks, the UWB readings
and the camera's detections; ``Scene.write(folder)`` writes a recording folder of the
interface spec plus the truth (``gt.csv``, ``tags_gt.csv``, ``calibration_true.json``).
``simulate_calibration_walk`` records one tag carrier walking alone in the same layout,
the input of the paper's system calibration.

Every random draw comes from the ``rng`` passed in, so a seed gives identical files.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import ClassVar

import numpy as np

from optincam.geometry.camera import CameraModel
from optincam.io.calibration import Calibration
from optincam.io.csvio import Column, read_csv_columns, write_csv_columns, write_text_atomic
from optincam.io.tables import Detections, Frames, GroundTruth, UwbReadings
from optincam.sim.camera_model import (
    DetectionSimParams,
    PeopleView,
    ground_truth,
    project_people,
    simulate_detections,
)
from optincam.sim.crowd import Bodies, CrowdParams, CrowdTrajectory, draw_bodies, simulate_crowd
from optincam.sim.layout import Layout, draw_layout
from optincam.sim.uwb_model import UwbSimParams, simulate_uwb, true_ukf_noise

__all__ = ["People", "Scene", "SceneConfig", "TagTruth", "make_layout", "simulate",
           "simulate_calibration_walk"]


@dataclass(frozen=True)
class SceneConfig:
    """What to simulate.

    Attributes:
        n_people: Number of people (default 12; the paper: 8-23).
        n_tags: Number of tag carriers, 1..n_people (default 2; tag ids ``tag0``,
            ``tag1``, ...; carriers are drawn at random among the people).
        duration_s: Length of the recording (default 60 s).
        fps: Camera frame rate (default 10).
        image_size: Camera image ``(width, height)`` (default 960 x 540).
        clock_offset_s: Constant clock offset, ``t_camera = t_uwb + clock_offset_s``
            (default 0).
        dt_s: Integration step of the walking model (default 0.05 s; at most half a frame).
        crowd: Walking model (defaults: :class:`CrowdParams`).
        uwb: UWB anchor model (defaults: :class:`UwbSimParams`: 5 Hz per tag, LoS noise
            4 cm / 2.5 deg / 3 deg, NLoS excess 0.15 m + Gamma(1.6, 0.3 m)).
        detector: Detector model (defaults: :class:`DetectionSimParams`).
    """

    n_people: int = 12
    n_tags: int = 2
    duration_s: float = 60.0
    fps: float = 10.0
    image_size: tuple[int, int] = (960, 540)
    clock_offset_s: float = 0.0
    dt_s: float = 0.05
    crowd: CrowdParams = field(default_factory=CrowdParams)
    uwb: UwbSimParams = field(default_factory=UwbSimParams)
    detector: DetectionSimParams = field(default_factory=DetectionSimParams)

    def __post_init__(self) -> None:
        if int(self.n_people) != self.n_people or self.n_people < 1:
            raise ValueError(f"n_people must be a positive integer, got {self.n_people}")
        if int(self.n_tags) != self.n_tags or not 1 <= self.n_tags <= self.n_people:
            raise ValueError(f"n_tags must be between 1 and n_people ({self.n_people}), "
                             f"got {self.n_tags}")
        for name in ("duration_s", "fps", "dt_s"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not np.isfinite(self.clock_offset_s):
            raise ValueError("clock_offset_s must be finite")
        if self.dt_s > 0.5 / self.fps + 1e-12:
            raise ValueError(f"dt_s ({self.dt_s}) must be at most half a frame interval")


@dataclass(frozen=True)
class TagTruth:
    """True tag positions, one row per UWB reading, in the same order as ``uwb.csv``.

    Attributes:
        t_s: (N,) reading time on the camera clock.
        tag_id: (N,) tag id.
        xyz_world_m: (N, 3) true tag position.
    """

    t_s: np.ndarray
    tag_id: np.ndarray
    xyz_world_m: np.ndarray

    SCHEMA: ClassVar[tuple[Column, ...]] = (Column("t_s"), Column("tag_id", "str"),
                                            Column("x_m"), Column("y_m"), Column("z_m"))

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_s", np.asarray(self.t_s, float).reshape(-1))
        object.__setattr__(self, "tag_id", np.array([str(v) for v in self.tag_id],
                                                    dtype=object))
        xyz = np.asarray(self.xyz_world_m, float).reshape(-1, 3)
        object.__setattr__(self, "xyz_world_m", xyz)
        if not len(self.t_s) == len(self.tag_id) == len(xyz):
            raise ValueError("TagTruth columns differ in length")

    def __len__(self) -> int:
        return len(self.t_s)

    def to_csv(self, path: str | Path) -> Path:
        """Write ``tags_gt.csv`` (``t_s,tag_id,x_m,y_m,z_m``)."""
        p = self.xyz_world_m
        return write_csv_columns(path, {"t_s": self.t_s, "tag_id": self.tag_id,
                                        "x_m": p[:, 0], "y_m": p[:, 1], "z_m": p[:, 2]},
                                 {"t_s": "%.6f"}, default_format="%.4f")

    @classmethod
    def from_csv(cls, path: str | Path) -> TagTruth:
        """Read ``tags_gt.csv``."""
        tab = read_csv_columns(path, cls.SCHEMA, what="tag truth")
        c = tab.columns
        xyz = np.column_stack([c["x_m"], c["y_m"], c["z_m"]]) if len(c["t_s"]) else \
            np.zeros((0, 3))
        return cls(t_s=c["t_s"], tag_id=c["tag_id"], xyz_world_m=xyz)


@dataclass(frozen=True)
class People:
    """The simulated people.

    Attributes:
        person_id: (P,) ids ``p0``, ``p1``, ... (str).
        height_m: (P,) height (top of the head).
        body_width_m: (P,) shoulder width.
        body_depth_m: (P,) chest depth.
        head_width_m: (P,) head width.
        tag_id: (P,) the tag each person carries, ``""`` for none.
        t_s: (T,) frame times.
        xy_world_m: (T, P, 2) body-centre ground positions at the frame times.
        heading_rad: (T, P) facing direction (from world x).
        present: (T, P) bool: in the scene (False only while away after leaving).
    """

    person_id: np.ndarray
    height_m: np.ndarray
    body_width_m: np.ndarray
    body_depth_m: np.ndarray
    head_width_m: np.ndarray
    tag_id: np.ndarray
    t_s: np.ndarray
    xy_world_m: np.ndarray
    heading_rad: np.ndarray
    present: np.ndarray

    def __len__(self) -> int:
        return len(self.person_id)


@dataclass(frozen=True)
class Scene:
    """A simulated recording with its truth.

    Attributes:
        config: What was simulated.
        layout: Area, camera, anchor.
        uwb: UWB readings (UWB clock), with ``nlos_true`` and signal-quality features.
        frames: Frame times (camera clock, from 0).
        detections: Simulated detector output.
        gt: Ground truth, one row per visible person per frame.
        tag_truth: True tag positions at the UWB reading times (camera clock).
        calibration: The true calibration.
        people: The people and their trajectories.
        view: The people as the camera sees them (true boxes, visibility) per frame.
        bodies: Body sizes, speeds and pockets.
        crowd: The fine-grained trajectories.
    """

    config: SceneConfig
    layout: Layout
    uwb: UwbReadings
    frames: Frames
    detections: Detections
    gt: GroundTruth
    tag_truth: TagTruth
    calibration: Calibration
    people: People
    view: PeopleView
    bodies: Bodies
    crowd: CrowdTrajectory

    @property
    def camera(self) -> CameraModel:
        """The true camera."""
        return self.layout.camera

    @property
    def nlos_fraction(self) -> float:
        """Share of the UWB readings that are NLoS."""
        return float(np.mean(self.uwb.nlos_true)) if len(self.uwb) else 0.0

    def summary(self) -> dict:
        """Counts for a one-line report."""
        return {"people": len(self.people), "tags": int(self.config.n_tags),
                "uwb_readings": len(self.uwb), "failed_rounds": int(self.uwb.failed.sum()),
                "nlos_fraction": round(self.nlos_fraction, 4), "frames": len(self.frames),
                "detections": len(self.detections), "gt_rows": len(self.gt)}

    def write(self, folder: str | Path, video: bool = True, person_ids: bool = True) -> Path:
        """Write the recording folder.

        Files: ``uwb.csv``, ``frames.csv``, ``camera.json``, ``detections.csv``,
        ``gt.csv``, ``tags_gt.csv``, ``calibration_true.json``, ``scene.json`` (the
        configuration and counts) and, with ``video``, ``video.mp4`` and (with
        ``person_ids``) the ``person_ids/`` folder: per video frame which person each
        pixel shows (format: :mod:`optincam.evaluation.pixels`). A ``person_ids/`` folder
        already in ``folder`` is removed first: it would not match the new files.

        Args:
            folder: Output folder (created).
            video: Also render ``video.mp4``.
            person_ids: With ``video``, also write ``person_ids/`` (in the same pass).

        Returns:
            The folder.
        """
        from optincam.evaluation.pixels import PERSON_IDS_DIR
        from optincam.sim.render import render_video

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        ids_dir = folder / PERSON_IDS_DIR
        if ids_dir.exists():  # the old recording's: never beside new files
            shutil.rmtree(ids_dir)
        self.uwb.to_csv(folder / "uwb.csv")
        self.frames.to_csv(folder / "frames.csv")
        self.camera.to_json(folder / "camera.json")
        self.detections.to_csv(folder / "detections.csv")
        self.gt.to_csv(folder / "gt.csv")
        self.tag_truth.to_csv(folder / "tags_gt.csv")
        self.calibration.to_json(folder / "calibration_true.json")
        info = {"config": _jsonable(asdict(self.config)), "summary": self.summary(),
                "area_corners_xy_m": self.layout.area.corners_xy_m.tolist()}
        write_text_atomic(folder / "scene.json", json.dumps(info, indent=2) + "\n")
        if video:
            render_video(self, folder / "video.mp4",
                         person_ids=ids_dir if person_ids else None)
        return folder


def _jsonable(x: object) -> object:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def make_layout(config: SceneConfig, rng: np.random.Generator) -> Layout:
    """The scene's fixed part (area, camera, anchor) for ``config``.

    Draws exactly one integer from ``rng`` (the layout seed), so calling it first on two
    generators with the same seed gives the same layout.
    """
    return draw_layout(config.image_size, rng)


def _static_fp_box(layout: Layout) -> np.ndarray | None:
    """A box on the back wall, beside the area, where the detector keeps seeing a person."""
    g = np.random.default_rng(layout.texture_seed + 7)
    x = layout.area.corners_xy_m[2, 0] + g.uniform(0.3, 1.2)
    x = x if g.random() < 0.5 else layout.area.corners_xy_m[3, 0] - g.uniform(0.3, 1.2)
    pts = np.array([[x - 0.25, layout.wall_y_m, 0.2], [x + 0.25, layout.wall_y_m, 1.6]])
    uv, depth = layout.camera.project(pts)
    w, h = layout.camera.image_size
    if not np.isfinite(uv).all() or (depth <= 0).any():
        return None
    box = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    if box[2] < 0 or box[0] > w or box[3] < 0 or box[1] > h:
        return None
    return box


def simulate(config: SceneConfig, rng: np.random.Generator, layout: Layout | None = None,
             ) -> Scene:
    """Simulate a scene.

    Args:
        config: What to simulate.
        rng: The only source of randomness.
        layout: The layout to use; None draws one first from ``rng`` (see
            :func:`make_layout`).

    Returns:
        The scene.
    """
    layout = make_layout(config, rng) if layout is None else layout
    P, K = int(config.n_people), int(config.n_tags)
    bodies = draw_bodies(rng, P, config.crowd)
    carriers = np.sort(rng.choice(P, K, replace=False))
    tag_ids = [f"tag{i}" for i in range(K)]
    person_ids = [f"p{i}" for i in range(P)]
    tag_of_person = [""] * P
    for tid, pi in zip(tag_ids, carriers, strict=True):
        tag_of_person[pi] = tid

    crowd = simulate_crowd(layout.area, bodies, config.duration_s, config.dt_s, config.crowd,
                           rng)
    uwb = simulate_uwb(layout.anchor, crowd, bodies, carriers, tag_ids, config.duration_s,
                       config.clock_offset_s, config.uwb, rng)

    n_frames = max(1, int(round(config.duration_s * config.fps)))
    t_frames = np.arange(n_frames) / config.fps
    st = crowd.sample(t_frames)
    xy, heading, present = st["xy_m"], st["heading_rad"], st["present"]
    view = project_people(layout.camera, xy, heading, present, bodies)
    gt = ground_truth(view, xy, person_ids, tag_of_person, config.image_size)
    detections = simulate_detections(view, config.image_size, config.detector, rng,
                                     static_fp_box=_static_fp_box(layout))

    calibration = Calibration(
        camera=layout.camera, anchor=layout.anchor,
        tag_height_m=float(np.mean(uwb.tag_xyz_m[:, 2])),
        head_width_m=float(np.mean(bodies.head_width_m)),
        clock_offset_s=float(config.clock_offset_s),
        ukf=true_ukf_noise(config.uwb), nlos_model=None)
    people = People(
        person_id=np.array(person_ids, dtype=object), height_m=bodies.height_m,
        body_width_m=bodies.body_width_m, body_depth_m=bodies.body_depth_m,
        head_width_m=bodies.head_width_m, tag_id=np.array(tag_of_person, dtype=object),
        t_s=t_frames, xy_world_m=xy, heading_rad=heading, present=present)
    tag_truth = TagTruth(t_s=uwb.t_camera_s, tag_id=uwb.readings.tag_id,
                         xyz_world_m=uwb.tag_xyz_m)
    return Scene(config=config, layout=layout, uwb=uwb.readings,
                 frames=Frames(frame=np.arange(n_frames), t_s=t_frames),
                 detections=detections, gt=gt, tag_truth=tag_truth, calibration=calibration,
                 people=people, view=view, bodies=bodies, crowd=crowd)


def simulate_calibration_walk(config: SceneConfig, rng: np.random.Generator,
                              seconds: float = 20.0, layout: Layout | None = None) -> Scene:
    """One tag carrier (``tag0``) walking alone through the area: the calibration demo.

    Pass the scene's ``layout`` (``scene.layout``) so that both recordings share camera
    and anchor; with None, the layout is drawn first from ``rng`` exactly as
    :func:`simulate` does, so generators with the same seed give the same layout.

    Args:
        config: The scene's configuration (image size, clock offset and models are used;
            people, tags and duration are replaced).
        rng: Random generator.
        seconds: Length of the walk.
        layout: The layout to share.

    Returns:
        A scene with one person and one tag.
    """
    if not np.isfinite(seconds) or seconds <= 0:
        raise ValueError(f"seconds must be positive, got {seconds}")
    cfg = replace(config, n_people=1, n_tags=1, duration_s=float(seconds),
                  crowd=replace(config.crowd, exit_rate_per_min=0.0,
                                pause_prob=min(config.crowd.pause_prob, 0.15)))
    layout = make_layout(cfg, rng) if layout is None else layout
    return simulate(cfg, rng, layout=layout)
