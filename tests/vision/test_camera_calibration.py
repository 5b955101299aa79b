"""Camera calibration on synthetic renders: checkerboards, an ArUco marker, ground points;
the ``optincam camera`` commands."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from optincam.geometry.camera import CameraModel
from optincam.io.errors import InputFileError
from optincam.vision import cli
from optincam.vision.camera_calibration import (
    board_points,
    calibrate_intrinsics,
    estimate_pose_aruco,
    estimate_pose_points,
    read_ground_points,
)

SIZE = (800, 600)
K_TRUE = np.array([[700.0, 0, 405.0], [0, 702.0, 296.0], [0, 0, 1]])
DIST_TRUE = np.array([-0.12, 0.03, 0.0, 0.0, 0.0])
BOARD = (9, 6)
SQUARE = 0.03
SS = 4  # supersampling for anti-aliased renders


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([rx, ry, rz], float))[0]


def _render_polys(polys: np.ndarray, colour: int, size: tuple[int, int], background: int
                  ) -> np.ndarray:
    """Fill (M, 4, 2) pixel quads (anti-aliased by supersampling)."""
    w, h = size
    big = np.full((h * SS, w * SS), background, np.uint8)
    shift = 4
    pts = np.round((polys * SS + (SS - 1) / 2) * (1 << shift)).astype(np.int32)
    for q in pts:
        cv2.fillConvexPoly(big, q, colour, lineType=cv2.LINE_8, shift=shift)
    return cv2.resize(big, size, interpolation=cv2.INTER_AREA)


def render_board(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """The board (inner corners BOARD, a white margin of one square) seen by the camera."""
    cols, rows = BOARD
    quads = []
    for i in range(-1, rows):
        for j in range(-1, cols):
            if (i + j) % 2:
                continue
            x0, y0 = j * SQUARE, i * SQUARE
            quads.append([[x0, y0, 0], [x0 + SQUARE, y0, 0], [x0 + SQUARE, y0 + SQUARE, 0],
                          [x0, y0 + SQUARE, 0]])
    q = np.array(quads, float)
    uv, _ = cv2.projectPoints(q.reshape(-1, 3), rvec, tvec, K_TRUE, DIST_TRUE)
    m = 1.5 * SQUARE
    paper = np.array([[[-m, -m, 0], [cols * SQUARE + m - SQUARE, -m, 0],
                       [cols * SQUARE + m - SQUARE, rows * SQUARE + m - SQUARE, 0],
                       [-m, rows * SQUARE + m - SQUARE, 0]]], float)
    puv, _ = cv2.projectPoints(paper.reshape(-1, 3), rvec, tvec, K_TRUE, DIST_TRUE)
    img = _render_polys(puv.reshape(1, 4, 2), 235, SIZE, 90)
    w, h = SIZE
    big = cv2.resize(img, (w * SS, h * SS), interpolation=cv2.INTER_NEAREST)
    shift = 4
    pts = np.round((uv.reshape(-1, 4, 2) * SS + (SS - 1) / 2) * (1 << shift)).astype(np.int32)
    for quad in pts:
        cv2.fillConvexPoly(big, quad, 15, lineType=cv2.LINE_8, shift=shift)
    return cv2.resize(big, SIZE, interpolation=cv2.INTER_AREA)


def board_views() -> list[np.ndarray]:
    centre = np.array([4 * SQUARE, 2.5 * SQUARE, 0])
    views = []
    for rx, ry, rz, dx, dy, z in [(0.0, 0.0, 0.0, 0.0, 0.0, 0.65),
                                  (0.5, 0.0, 0.1, -0.05, 0.0, 0.7),
                                  (-0.45, 0.2, -0.1, 0.06, 0.03, 0.7),
                                  (0.1, 0.5, 0.2, -0.1, -0.05, 0.75),
                                  (0.2, -0.5, -0.2, 0.1, 0.06, 0.7),
                                  (-0.3, -0.3, 0.4, 0.12, -0.08, 0.6),
                                  (0.35, 0.35, -0.3, -0.12, 0.08, 0.62),
                                  (0.0, 0.1, 1.2, 0.0, 0.0, 0.55)]:
        R = _rot(rx, ry, rz)
        t = np.array([dx, dy, z]) - R @ centre
        views.append(render_board(cv2.Rodrigues(R)[0], t))
    return views


@pytest.fixture(scope="module")
def views() -> list[np.ndarray]:
    return board_views()


def test_intrinsics_recovered_from_rendered_checkerboards(views: list[np.ndarray]) -> None:
    K, dist, rms = calibrate_intrinsics(views, BOARD, SQUARE)
    assert rms < 0.3
    np.testing.assert_allclose([K[0, 0], K[1, 1]], [700.0, 702.0], rtol=0.01)
    np.testing.assert_allclose([K[0, 2], K[1, 2]], [405.0, 296.0], atol=4.0)
    assert abs(dist[0] - DIST_TRUE[0]) < 0.03
    # Back-projection agrees with the true model where the boards were seen.
    uv = np.array([[150.0, 100.0], [650.0, 500.0], [400.0, 300.0], [200.0, 450.0]])
    ours = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    true = cv2.undistortPoints(uv.reshape(-1, 1, 2), K_TRUE, DIST_TRUE).reshape(-1, 2)
    assert np.abs(ours - true).max() < 0.002  # < ~1.4 px at f = 700


def test_intrinsics_errors(views: list[np.ndarray]) -> None:
    blank = np.full((600, 800, 3), 128, np.uint8)
    with pytest.raises(ValueError, match="found in 1 of 3 images.*image 1, image 2"):
        calibrate_intrinsics([views[0], blank, blank], BOARD, SQUARE)
    with pytest.raises(ValueError, match="differs"):
        calibrate_intrinsics([views[0], np.zeros((10, 10, 3), np.uint8)], BOARD, SQUARE)


# ------------------------------------------------------------------ ArUco


def ground_camera() -> tuple[np.ndarray, np.ndarray]:
    """A camera 1.6 m up, 2 m back, looking down at the world origin."""
    c = np.array([0.4, -2.0, 1.6])
    f = -c / np.linalg.norm(c)
    r = np.cross(f, [0, 0, 1.0])
    r /= np.linalg.norm(r)
    R = np.stack([r, np.cross(f, r), f])
    return R, -R @ c


def render_marker(R: np.ndarray, t: np.ndarray, marker_id: int = 7, length: float = 0.2,
                  at: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """An ArUco marker (DICT_4X4_50) lying on the ground, centred at ``at``, warped into a
    gray image by the homography of the known pose."""
    dic = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    m = 300
    marker = cv2.aruco.generateImageMarker(dic, marker_id, m)
    quiet = m // 6
    canvas = np.full((m + 2 * quiet, m + 2 * quiet), 255, np.uint8)
    canvas[quiet:quiet + m, quiet:quiet + m] = marker
    # canvas pixel (x, y) -> marker-plane (X, Y): pixel edges -0.5 .. m - 0.5 span the marker.
    s = length / m
    A = np.array([[s, 0, -length / 2 - s * (quiet - 0.5) + at[0]],
                  [0, -s, length / 2 + s * (quiet - 0.5) + at[1]],
                  [0, 0, 1.0]])
    H = K_TRUE @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
    img = np.full((SIZE[1], SIZE[0]), 128, np.uint8)
    big_H = np.diag([SS, SS, 1.0]) @ np.array([[1, 0, (SS - 1) / (2 * SS)],
                                                [0, 1, (SS - 1) / (2 * SS)], [0, 0, 1]]) @ H
    big = cv2.resize(img, (SIZE[0] * SS, SIZE[1] * SS), interpolation=cv2.INTER_NEAREST)
    cv2.warpPerspective(canvas, big_H, (SIZE[0] * SS, SIZE[1] * SS), dst=big,
                        flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
    return cv2.resize(big, SIZE, interpolation=cv2.INTER_AREA)


def _pose_errors(R: np.ndarray, t: np.ndarray, R0: np.ndarray, t0: np.ndarray
                 ) -> tuple[float, float]:
    c, c0 = -R.T @ t, -R0.T @ t0
    ang = np.degrees(np.linalg.norm(cv2.Rodrigues(R @ R0.T)[0]))
    return float(np.linalg.norm(c - c0)), float(ang)


def test_aruco_pose_recovered() -> None:
    R0, t0 = ground_camera()
    img = render_marker(R0, t0)
    R, t = estimate_pose_aruco(img, K_TRUE, None, 0.2)
    dc, da = _pose_errors(R, t, R0, t0)
    assert dc < 0.01 and da < 0.5
    # The render puts the marker image's top-left corner at world (-L/2, +L/2, 0) (the
    # documented axes), so matching R0 checks them; and the camera is above the ground.
    assert (-R.T @ t)[2] > 1.5
    R2, _ = estimate_pose_aruco(img, K_TRUE, np.zeros(5), 0.2, "DICT_4X4_50", marker_id=7)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    # The pattern alignment beats OpenCV's corner refinement alone.
    R3, t3 = estimate_pose_aruco(img, K_TRUE, None, 0.2, refine=False)
    assert _pose_errors(R3, t3, R0, t0)[0] > 2 * dc
    # Blur, lower contrast and noise.
    rng = np.random.default_rng(0)
    poor = np.clip(cv2.GaussianBlur(img, (0, 0), 1.0) * 0.7 + 30
                   + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    dc, da = _pose_errors(*estimate_pose_aruco(poor, K_TRUE, None, 0.2), R0, t0)
    assert dc < 0.02 and da < 0.5


def test_aruco_errors() -> None:
    R0, t0 = ground_camera()
    with pytest.raises(ValueError, match="no ArUco marker"):
        estimate_pose_aruco(np.full((600, 800), 128, np.uint8), K_TRUE, None, 0.2)
    img = render_marker(R0, t0, marker_id=3)
    with pytest.raises(ValueError, match="marker 5 not found.*\\[3\\]"):
        estimate_pose_aruco(img, K_TRUE, None, 0.2, marker_id=5)
    two = np.minimum(img, render_marker(R0, t0, marker_id=9, at=(0.5, 0.5)))
    with pytest.raises(ValueError, match="several"):
        estimate_pose_aruco(two, K_TRUE, None, 0.2)
    with pytest.raises(ValueError, match="dictionary"):
        estimate_pose_aruco(img, K_TRUE, None, 0.2, dictionary="DICT_NOPE")


# ------------------------------------------------------------------ ground points


def ground_points(n: int, noise_px: float, seed: int = 0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    R0, t0 = ground_camera()
    rng = np.random.default_rng(seed)
    w = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-0.5, 3, n), np.zeros(n)])
    uv, _ = cv2.projectPoints(w, cv2.Rodrigues(R0)[0], t0, K_TRUE, DIST_TRUE)
    return w, uv.reshape(-1, 2) + rng.normal(0, noise_px, (n, 2)), R0, t0


def test_pose_from_ground_points() -> None:
    w, px, R0, t0 = ground_points(30, 0.3)
    R, t, rms = estimate_pose_points(w, px, K_TRUE, DIST_TRUE)
    dc, da = _pose_errors(R, t, R0, t0)
    assert dc < 0.01 and da < 0.5
    assert 0.2 < rms < 0.6
    # Four exact points suffice; fewer are an error.
    w4, px4, _, _ = ground_points(4, 0.0, seed=1)
    R4, t4, rms4 = estimate_pose_points(w4[:, :2], px4, K_TRUE, DIST_TRUE)
    assert rms4 < 1e-3 and _pose_errors(R4, t4, R0, t0)[0] < 1e-3
    with pytest.raises(ValueError, match="at least 4"):
        estimate_pose_points(w4[:3], px4[:3], K_TRUE)


def test_read_ground_points(tmp_path: Path) -> None:
    p = tmp_path / "pts.csv"
    p.write_text("u,v,x_m,y_m,label\n1,2,0,0,a\n3,4,1,0,b\n5,6,1,1,c\n7,8,0,1,d\n")
    w, px = read_ground_points(p)
    np.testing.assert_allclose(w[:, 2], 0.0)
    np.testing.assert_allclose(px[1], [3, 4])
    p.write_text("u,v,x_m,y_m,z_m\n1,2,0,0,0\n3,4,1,0,0.5\n5,6,1,1,0\n7,8,0,1,x\n")
    with pytest.raises(InputFileError, match="pts.csv:5"):
        read_ground_points(p)
    p.write_text("u,v,x_m\n1,2,0\n")
    with pytest.raises(InputFileError, match="y_m"):
        read_ground_points(p)
    p.write_text("u,v,x_m,y_m\n1,2,0,0\n3,4,1,0\n")
    with pytest.raises(InputFileError, match="at least 4"):
        read_ground_points(p)
    with pytest.raises(InputFileError, match="not found"):
        read_ground_points(tmp_path / "none.csv")


# ------------------------------------------------------------------ CLI


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="optincam")
    cli.add_parser(parser.add_subparsers(dest="command", required=True))
    return cli.run(parser.parse_args(argv))


def test_cli_intrinsics_then_pose(tmp_path: Path, views: list[np.ndarray],
                                  capsys: pytest.CaptureFixture[str]) -> None:
    paths = []
    for i, v in enumerate(views):
        paths.append(tmp_path / f"board{i}.png")
        cv2.imwrite(str(paths[-1]), v)
    cam_json = tmp_path / "camera.json"
    assert _cli(["camera", "intrinsics", *map(str, paths), "--board", "9x6", "--square",
                 "0.03", "--out", str(cam_json)]) == 0
    cam = CameraModel.from_json(cam_json)
    assert cam.image_size == SIZE and abs(cam.fx - 700) < 7
    assert "rms=" in capsys.readouterr().out
    # Pose from a marker image.
    R0, t0 = ground_camera()
    marker_png = tmp_path / "marker.png"
    cv2.imwrite(str(marker_png), render_marker(R0, t0))
    out = tmp_path / "posed.json"
    assert _cli(["camera", "pose", str(marker_png), "--camera", str(cam_json),
                 "--marker-length", "0.2", "--out", str(out)]) == 0
    posed = CameraModel.from_json(out)
    assert np.linalg.norm(posed.centre_world_m - (-R0.T @ t0)) < 0.03
    # Pose from points, written back into --camera.
    w, px, _, _ = ground_points(20, 0.2)
    pts = tmp_path / "pts.csv"
    pts.write_text("u,v,x_m,y_m\n" + "".join(f"{a},{b},{c},{d}\n" for (a, b), (c, d, _) in
                                             zip(px, w, strict=True)))
    assert _cli(["camera", "pose", "--points", str(pts), "--camera", str(cam_json)]) == 0
    again = CameraModel.from_json(cam_json)
    assert np.linalg.norm(again.centre_world_m - (-R0.T @ t0)) < 0.05
    # Intrinsics again keeps that pose.
    assert _cli(["camera", "intrinsics", *map(str, paths[:4]), "--board", "9x6", "--square",
                 "0.03", "--out", str(cam_json)]) == 0
    np.testing.assert_allclose(CameraModel.from_json(cam_json).R, again.R)
    assert json.loads(cam_json.read_text())["image_size"] == list(SIZE)


def test_cli_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((60, 80, 3), 128, np.uint8))
    assert _cli(["camera", "intrinsics", str(blank), "--board", "9x6", "--square", "0.03",
                 "--out", str(tmp_path / "c.json")]) == 2
    assert "found in 0 of 1" in capsys.readouterr().err
    assert _cli(["camera", "pose", "--camera", str(tmp_path / "missing.json")]) == 2
    assert "either an IMAGE" in capsys.readouterr().err
    assert _cli(["camera", "pose", "--points", str(tmp_path / "p.csv"), "--camera",
                 str(tmp_path / "missing.json")]) == 2
    assert "not found" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _cli(["camera", "intrinsics", str(blank), "--board", "9by6", "--square", "1",
              "--out", "x"])
    assert board_points((3, 2), 0.5)[-1].tolist() == [1.0, 0.5, 0.0]
