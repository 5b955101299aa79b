"""``optincam camera ...``: camera calibration commands.

::

    optincam camera intrinsics IMAGES... --board 9x6 --square 0.025 --out camera.json
    optincam camera pose IMAGE --camera camera.json --marker-length 0.2 [--marker-id N]
                              [--dictionary DICT_4X4_50] [--out camera.json]
    optincam camera pose --points FILE --camera camera.json [--out camera.json]

``intrinsics`` writes K, dist and image_size; it keeps R and t of an existing ``--out``
file of the same image size, else writes the identity pose (run ``pose`` next).
``pose`` reads the intrinsics from ``--camera`` and writes the file with the new R and t
(to ``--camera`` itself when ``--out`` is not given). Every command exits 0 on success and
2 with a one-line message on bad input.

The main CLI calls :func:`add_parser` with its subparsers and :func:`run` with the parsed
arguments.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from optincam.geometry.camera import CameraModel


def _board(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"board must be COLSxROWS inner corners, e.g. 9x6, "
                                         f"got {text!r}") from None
    if cols < 2 or rows < 2:
        raise argparse.ArgumentTypeError(f"board needs at least 2x2 inner corners: {text!r}")
    return cols, rows


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be positive: {text!r}")
    return v


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``camera`` command to an ``argparse`` subparsers object.

    Args:
        subparsers: The result of ``parser.add_subparsers()``.

    Returns:
        The ``camera`` parser (its ``func`` default is :func:`run`).
    """
    p = subparsers.add_parser("camera", help="camera calibration (intrinsics, pose)",
                              description="Camera calibration: intrinsics from checkerboard "
                                          "images, pose from an ArUco marker or ground points.")
    sub = p.add_subparsers(dest="camera_command", metavar="{intrinsics,pose}")
    sub.required = True
    pi = sub.add_parser("intrinsics", help="intrinsics from checkerboard images")
    pi.add_argument("images", nargs="+", type=Path, help="checkerboard images")
    pi.add_argument("--board", type=_board, required=True,
                    help="inner corners COLSxROWS, e.g. 9x6")
    pi.add_argument("--square", type=_positive, required=True, help="square side, metres")
    pi.add_argument("--out", type=Path, required=True, help="camera.json to write")
    pp = sub.add_parser("pose", help="camera pose from an ArUco marker or ground points")
    pp.add_argument("image", nargs="?", type=Path,
                    help="image of the ArUco marker lying on the ground (world origin)")
    pp.add_argument("--points", type=Path,
                    help="CSV u,v,x_m,y_m[,z_m] of points with known world position")
    pp.add_argument("--camera", type=Path, required=True,
                    help="camera.json with the intrinsics")
    pp.add_argument("--marker-length", type=_positive, help="marker side, metres")
    pp.add_argument("--marker-id", type=int, default=None,
                    help="marker id (default: the only marker in the image)")
    pp.add_argument("--dictionary", default="DICT_4X4_50", help="ArUco dictionary name")
    pp.add_argument("--out", type=Path, default=None,
                    help="camera.json to write (default: --camera)")
    p.set_defaults(func=run)
    return p


def _fail(msg: str) -> int:
    print(f"optincam camera: error: {msg}", file=sys.stderr)
    return 2


def _existing_pose(path: Path, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray] | None:
    if not path.is_file():
        return None
    try:
        cam = CameraModel.from_json(path)
    except ValueError:
        return None
    if tuple(cam.image_size) != tuple(size):
        return None
    return cam.R, cam.t


def _run_intrinsics(args: argparse.Namespace) -> int:
    import cv2

    from optincam.vision.camera_calibration import calibrate_intrinsics

    first = cv2.imread(str(args.images[0]), cv2.IMREAD_COLOR)
    if first is None:
        return _fail(f"{args.images[0]}: cannot read this image")
    size = (int(first.shape[1]), int(first.shape[0]))
    K, dist, rms = calibrate_intrinsics(args.images, args.board, args.square)
    pose = _existing_pose(args.out, size)
    R, t = pose if pose is not None else (np.eye(3), np.zeros(3))
    CameraModel(K=K, dist=dist, R=R, t=t, image_size=size).to_json(args.out)
    print(f"intrinsics from {len(args.images)} images ({size[0]}x{size[1]}): "
          f"fx={K[0, 0]:.1f} fy={K[1, 1]:.1f} cx={K[0, 2]:.1f} cy={K[1, 2]:.1f} "
          f"dist={np.array2string(dist, precision=4)} rms={rms:.3f} px")
    print(f"wrote {args.out}" + ("" if pose is not None else
                                 " (pose not set: run 'optincam camera pose')"))
    return 0


def _run_pose(args: argparse.Namespace) -> int:
    from optincam.vision.camera_calibration import (
        estimate_pose_aruco,
        estimate_pose_points,
        read_ground_points,
        reprojection_rms,
    )

    if (args.image is None) == (args.points is None):
        return _fail("give either an IMAGE of an ArUco marker or --points FILE")
    cam = CameraModel.from_json(args.camera)
    out = args.out or args.camera
    if args.points is not None:
        world, pixels = read_ground_points(args.points)
        R, t, rms = estimate_pose_points(world, pixels, cam.K, cam.dist)
        what = f"{len(world)} points from {args.points}"
    else:
        if args.marker_length is None:
            return _fail("--marker-length is required with an ArUco image")
        import cv2

        img = cv2.imread(str(args.image), cv2.IMREAD_COLOR)
        if img is None:
            return _fail(f"{args.image}: cannot read this image")
        if (img.shape[1], img.shape[0]) != tuple(cam.image_size):
            return _fail(f"{args.image}: size {img.shape[1]}x{img.shape[0]} differs from the "
                         f"camera's {cam.image_size[0]}x{cam.image_size[1]}")
        R, t = estimate_pose_aruco(img, cam.K, cam.dist, args.marker_length,
                                   args.dictionary, args.marker_id)
        from optincam.vision.camera_calibration import (
            detect_markers,
            marker_object_points,
            refine_marker_corners,
        )

        ids, corners = detect_markers(img, args.dictionary)
        k = 0 if args.marker_id is None else int(np.flatnonzero(ids == args.marker_id)[0])
        refined = refine_marker_corners(img, corners[k], int(ids[k]), args.dictionary)
        rms = reprojection_rms(marker_object_points(args.marker_length), refined,
                               cam.K, cam.dist, R, t)
        what = f"ArUco marker {int(ids[k])} in {args.image}"
    new = CameraModel(K=cam.K, dist=cam.dist, R=R, t=t, image_size=cam.image_size)
    new.to_json(out)
    c = new.centre_world_m
    print(f"pose from {what}: camera centre ({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) m, "
          f"reprojection rms {rms:.3f} px")
    print(f"wrote {out}")
    return 0


def run(args: argparse.Namespace) -> int:
    """Run a parsed ``camera`` command.

    Args:
        args: Parsed arguments (from :func:`add_parser`'s parser).

    Returns:
        Exit status: 0 on success, 2 on bad input.
    """
    try:
        if args.camera_command == "intrinsics":
            return _run_intrinsics(args)
        if args.camera_command == "pose":
            return _run_pose(args)
        return _fail(f"unknown camera command {args.camera_command!r}")
    except (ValueError, FileNotFoundError, OSError) as e:
        return _fail(str(e))


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m optincam.vision.cli camera ...``)."""
    parser = argparse.ArgumentParser(prog="optincam")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return run(args)


if __name__ == "__main__":
    raise SystemExit(main())
