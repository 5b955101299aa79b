"""Camera calibration with OpenCV: intrinsics from checkerboard images, pose from an ArUco
marker on the ground or from ground points with known world coordinates.

Conventions (spec): ``x_cam = R @ x_world + t``; world frame right-handed, z up, ground
``z = 0``; ``dist`` in OpenCV order ``(k1, k2, p1, p2, k3)``.

ArUco world frame: the marker lies flat on the ground, printed face up, and defines the
world origin at its centre. World x points from the marker's left edge to its right edge
and world y from its bottom edge to its top edge, "left/right/top/bottom" as in the
marker image ``cv2.aruco.generateImageMarker`` draws (its top edge is the one between the
first two detected corners); z = x cross y points up, out of the printed face. This is
OpenCV's own marker frame, so world = marker frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from optincam.io.csvio import Column, read_csv_columns
from optincam.io.errors import InputFileError

ImageLike = np.ndarray | str | Path


def _read_image(img: ImageLike, what: str = "image") -> np.ndarray:
    if isinstance(img, (str, Path)):
        path = Path(img)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: {what} not found")
        arr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if arr is None:
            raise ValueError(f"{path}: OpenCV cannot read this {what}")
        return arr
    arr = np.asarray(img)
    if arr.ndim not in (2, 3) or arr.size == 0:
        raise ValueError(f"{what}: expected an (H, W) or (H, W, 3) array, got {arr.shape}")
    if arr.dtype != np.uint8:
        arr = np.clip(arr, 0, 255).astype(np.uint8)
    return arr


def _gray(img: np.ndarray) -> np.ndarray:
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def board_points(board: tuple[int, int], square_m: float) -> np.ndarray:
    """Inner-corner positions of a checkerboard in its own plane.

    Args:
        board: ``(cols, rows)`` inner corners.
        square_m: Square side in metres.

    Returns:
        (cols * rows, 3) points ``(x, y, 0)``, row by row (OpenCV's corner order).
    """
    cols, rows = board
    yy, xx = np.mgrid[0:rows, 0:cols]
    return np.stack([xx.ravel(), yy.ravel(), np.zeros(cols * rows)], 1) * float(square_m)


def find_board_corners(image: ImageLike, board: tuple[int, int]) -> np.ndarray | None:
    """Checkerboard inner corners to sub-pixel accuracy.

    Args:
        image: Image or path.
        board: ``(cols, rows)`` inner corners.

    Returns:
        (cols * rows, 2) corners in pixels, or None when the board is not found.
    """
    gray = _gray(_read_image(image))
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, tuple(int(v) for v in board), flags=flags)
    if not found or corners is None:
        return None
    c = corners.reshape(-1, 2)
    cols = int(board[0])
    spacing = float(np.median(np.linalg.norm(np.diff(c.reshape(-1, cols, 2), axis=1), axis=-1)))
    win = int(np.clip(spacing * 0.4, 2, 11))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    refined = cv2.cornerSubPix(gray, corners.astype(np.float32), (win, win), (-1, -1), crit)
    return refined.reshape(-1, 2).astype(np.float64)


def calibrate_intrinsics(images: Sequence[ImageLike], board: tuple[int, int], square_m: float,
                         min_views: int = 3, flags: int = 0
                         ) -> tuple[np.ndarray, np.ndarray, float]:
    """Intrinsics from checkerboard views (``findChessboardCorners`` + ``cornerSubPix`` +
    ``calibrateCamera``).

    Args:
        images: Images (arrays or paths), all of the same size.
        board: ``(cols, rows)`` inner corners (e.g. ``(9, 6)``).
        square_m: Square side in metres.
        min_views: Fewest views with the board found.
        flags: ``cv2.calibrateCamera`` flags.

    Returns:
        ``(K, dist, rms)``: (3, 3) intrinsics, (5,) distortion, RMS reprojection error
        in pixels.

    Raises:
        ValueError: Too few views with the board, or images of different sizes.
    """
    if not square_m > 0:
        raise ValueError(f"square size must be positive, got {square_m}")
    obj = board_points(board, square_m).astype(np.float32)
    obj_pts, img_pts, missing = [], [], []
    size: tuple[int, int] | None = None
    for i, im in enumerate(images):
        arr = _read_image(im)
        hw = (arr.shape[1], arr.shape[0])
        name = str(im) if isinstance(im, (str, Path)) else f"image {i}"
        if size is None:
            size = hw
        elif hw != size:
            raise ValueError(f"{name}: size {hw[0]}x{hw[1]} differs from the first image's "
                             f"{size[0]}x{size[1]}")
        c = find_board_corners(arr, board)
        if c is None:
            missing.append(name)
            continue
        obj_pts.append(obj)
        img_pts.append(c.astype(np.float32).reshape(-1, 1, 2))
    if len(obj_pts) < min_views or size is None:
        raise ValueError(f"checkerboard {board[0]}x{board[1]} found in {len(obj_pts)} of "
                         f"{len(list(images))} images, need {min_views}"
                         + (f"; not found in: {', '.join(missing[:10])}" if missing else ""))
    rms, K, dist, _, _ = cv2.calibrateCamera(obj_pts, img_pts, size, None, None, flags=flags)
    d = np.zeros(5)
    dist = np.asarray(dist, float).ravel()
    d[: min(5, dist.size)] = dist[:5]
    return np.asarray(K, float), d, float(rms)


def _dist5(dist: np.ndarray | None) -> np.ndarray:
    d = np.zeros(5)
    if dist is not None:
        v = np.asarray(dist, float).ravel()
        d[: min(5, v.size)] = v[:5]
    return d


def _aruco_dictionary(dictionary: int | str) -> cv2.aruco.Dictionary:
    if isinstance(dictionary, str):
        name = dictionary if dictionary.startswith("DICT_") else f"DICT_{dictionary}"
        if not hasattr(cv2.aruco, name):
            raise ValueError(f"unknown ArUco dictionary {dictionary!r} (e.g. DICT_4X4_50)")
        dictionary = int(getattr(cv2.aruco, name))
    return cv2.aruco.getPredefinedDictionary(int(dictionary))


def marker_object_points(marker_length_m: float) -> np.ndarray:
    """(4, 3) marker corners in the world frame, in ArUco's corner order (top-left,
    top-right, bottom-right, bottom-left of the marker image)."""
    h = marker_length_m / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def detect_markers(image: ImageLike, dictionary: int | str = cv2.aruco.DICT_4X4_50
                   ) -> tuple[np.ndarray, np.ndarray]:
    """ArUco markers in an image (sub-pixel corner refinement).

    Returns:
        ``(ids, corners)``: (M,) ids and (M, 4, 2) corner pixels.
    """
    gray = _gray(_read_image(image))
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementMinAccuracy = 0.01
    params.cornerRefinementMaxIterations = 100
    det = cv2.aruco.ArucoDetector(_aruco_dictionary(dictionary), params)
    corners, ids, _ = det.detectMarkers(gray)
    if ids is None or len(ids) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 4, 2))
    return (np.asarray(ids, np.int64).ravel(),
            np.asarray(corners, float).reshape(-1, 4, 2))


def refine_marker_corners(image: ImageLike, corners: np.ndarray, marker_id: int,
                          dictionary: int | str = cv2.aruco.DICT_4X4_50) -> np.ndarray:
    """Refine a marker's corners by aligning its known pattern to the image (ECC).

    OpenCV's sub-pixel refinement treats the outer corners as saddle points, which they are
    not, and is off by a few tenths of a pixel. Here the marker's ideal image (with a
    one-module white quiet zone) is aligned to the image by an enhanced-correlation
    homography (``cv2.findTransformECC``, invariant to contrast and brightness), starting
    from the detected corners; the refined corners are the template's corners mapped by
    that homography. When the alignment fails or moves a corner by more than 10 % of the
    marker side, the input corners are returned.

    Args:
        image: The image (gray or BGR) or its path.
        corners: (4, 2) detected corners (ArUco order).
        marker_id: The marker's id.
        dictionary: Its dictionary.

    Returns:
        (4, 2) corners.
    """
    gray = _gray(_read_image(image)).astype(np.float32)
    corners = np.asarray(corners, float).reshape(4, 2)
    dic = _aruco_dictionary(dictionary)
    side = float(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1).max())
    bits = int(dic.markerSize) + 2
    px = int(np.clip(round(side / bits), 4, 32))
    m = bits * px
    tmpl = np.full((m + 2 * px, m + 2 * px), 255, np.uint8)
    tmpl[px:px + m, px:px + m] = cv2.aruco.generateImageMarker(dic, int(marker_id), m)
    a, b = px - 0.5, px + m - 0.5
    src = np.array([[a, a], [b, a], [b, b], [a, b]], np.float32)
    H = cv2.getPerspectiveTransform(src, corners.astype(np.float32)).astype(np.float32)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6)
    try:
        _, H = cv2.findTransformECC(tmpl.astype(np.float32), gray, H, cv2.MOTION_HOMOGRAPHY,
                                    crit, None, 1)
    except cv2.error:
        return corners
    out = cv2.perspectiveTransform(src.reshape(-1, 1, 2), H.astype(np.float64)).reshape(4, 2)
    if not np.isfinite(out).all() or np.abs(out - corners).max() > 0.1 * side:
        return corners
    return out


def estimate_pose_aruco(image: ImageLike, K: np.ndarray, dist: np.ndarray | None,
                        marker_length_m: float,
                        dictionary: int | str = cv2.aruco.DICT_4X4_50,
                        marker_id: int | None = None, refine: bool = True
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Camera pose from one ArUco marker lying on the ground at the world origin.

    See the module docstring for the marker -> world axes. The corners are refined with
    :func:`refine_marker_corners` (unless ``refine`` is False), then the pose is solved
    with ``SOLVEPNP_IPPE_SQUARE`` and Levenberg-Marquardt refinement.

    Args:
        image: Image or path.
        K: (3, 3) intrinsics.
        dist: (5,) distortion (None: none).
        marker_length_m: Side of the marker's black square, metres.
        dictionary: ArUco dictionary (``cv2.aruco.DICT_*`` value or name).
        marker_id: The marker to use; None: the image must show exactly one marker.
        refine: Refine the corners by aligning the marker pattern.

    Returns:
        ``(R, t)``: (3, 3) world-to-camera rotation and (3,) translation.

    Raises:
        ValueError: No marker, the wanted id missing, or several markers and no id given.
    """
    if not marker_length_m > 0:
        raise ValueError(f"marker length must be positive, got {marker_length_m}")
    img_arr = _read_image(image)
    ids, corners = detect_markers(img_arr, dictionary)
    if len(ids) == 0:
        raise ValueError("no ArUco marker found in the image")
    if marker_id is None:
        if len(ids) > 1:
            raise ValueError(f"several ArUco markers found (ids {sorted(ids.tolist())}); "
                             f"pass marker_id")
        k = 0
    else:
        hits = np.flatnonzero(ids == int(marker_id))
        if len(hits) == 0:
            raise ValueError(f"ArUco marker {marker_id} not found (found ids "
                             f"{sorted(ids.tolist())})")
        k = int(hits[0])
    obj = marker_object_points(float(marker_length_m))
    K = np.asarray(K, float)
    d = _dist5(dist)
    c = refine_marker_corners(img_arr, corners[k], int(ids[k]), dictionary) if refine \
        else corners[k]
    img = c.reshape(4, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, d, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        raise ValueError("solvePnP failed on the marker corners")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, d, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    return R, np.asarray(tvec, float).ravel()


def reprojection_rms(world_xyz: np.ndarray, pixels: np.ndarray, K: np.ndarray,
                     dist: np.ndarray | None, R: np.ndarray, t: np.ndarray) -> float:
    """RMS pixel distance between ``pixels`` (N, 2) and the projections of ``world_xyz``."""
    rvec, _ = cv2.Rodrigues(np.asarray(R, float))
    proj, _ = cv2.projectPoints(np.asarray(world_xyz, float).reshape(-1, 1, 3), rvec,
                                np.asarray(t, float).reshape(3, 1), np.asarray(K, float),
                                _dist5(dist))
    err = proj.reshape(-1, 2) - np.asarray(pixels, float).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def estimate_pose_points(world_xyz: np.ndarray, pixels: np.ndarray, K: np.ndarray,
                         dist: np.ndarray | None = None
                         ) -> tuple[np.ndarray, np.ndarray, float]:
    """Camera pose from points of known world position (e.g. marks on the ground).

    ``SOLVEPNP_SQPNP`` (any configuration, planar included) then Levenberg-Marquardt
    refinement.

    Args:
        world_xyz: (N, 3) world points, N >= 4.
        pixels: (N, 2) their pixels.
        K: (3, 3) intrinsics.
        dist: (5,) distortion (None: none).

    Returns:
        ``(R, t, rms_px)``: rotation, translation and RMS reprojection error.

    Raises:
        ValueError: Fewer than 4 points, mismatched shapes or non-finite values.
    """
    w = np.asarray(world_xyz, float)
    if w.ndim == 2 and w.shape[1] == 2:
        w = np.column_stack([w, np.zeros(len(w))])
    px = np.asarray(pixels, float)
    if w.ndim != 2 or w.shape[1] != 3 or px.shape != (len(w), 2):
        raise ValueError(f"expected (N, 3) world points and (N, 2) pixels, got {w.shape} "
                         f"and {px.shape}")
    if len(w) < 4:
        raise ValueError(f"pose from points needs at least 4 points, got {len(w)}")
    if not (np.isfinite(w).all() and np.isfinite(px).all()):
        raise ValueError("world points and pixels must be finite")
    K = np.asarray(K, float)
    d = _dist5(dist)
    obj = w.reshape(-1, 1, 3)
    img = px.reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, d, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        raise ValueError("solvePnP failed (degenerate points?)")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, d, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    t = np.asarray(tvec, float).ravel()
    return R, t, reprojection_rms(w, px, K, d, R, t)


GROUND_POINT_SCHEMA = (
    Column("u"), Column("v"), Column("x_m"), Column("y_m"),
    Column("z_m", required=False, default=0.0),
)


def read_ground_points(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a ground-points file: CSV with header ``u,v,x_m,y_m[,z_m]`` (pixels and world
    metres; ``z_m`` defaults to 0, the ground).

    Args:
        path: The file.

    Returns:
        ``(world_xyz, pixels)``: (N, 3) and (N, 2).

    Raises:
        InputFileError: Missing file, missing column, bad value (naming file and line),
            or fewer than 4 points.
    """
    tab = read_csv_columns(path, GROUND_POINT_SCHEMA, what="ground-point")
    c = tab.columns
    n = len(c["u"])
    if n < 4:
        raise InputFileError(path, f"need at least 4 points for a camera pose, got {n}")
    world = np.column_stack([c["x_m"], c["y_m"], c["z_m"]])
    pixels = np.column_stack([c["u"], c["v"]])
    return world, pixels
