"""A run's tracklets in the MOTChallenge 2015 text format (``optincam export-mot``).

One line per tracked person per frame, no header, comma-separated:
``frame, id, bb_left, bb_top, bb_width, bb_height, conf, x, y, z`` where

* ``frame`` is 1-based (``tracklets.csv`` frame + 1);
* ``id`` is 1-based too (``track_id`` + 1: MOTChallenge ids are positive; ``track_id`` is
  kept in the identities file);
* the box is ``x1, y1, x2 - x1, y2 - y1`` in pixels and ``conf`` the detection score;
* ``x, y`` are the tracklet's ground position in world metres (``x_m, y_m``), ``-1, -1``
  where it has none; ``z`` is always ``-1`` (the positions are on the ground plane).

Lines are sorted by frame, then id. With identities (``--identities``) a second file,
``OUT.identities.csv`` beside ``OUT.txt``, says who each MOT line shows: one row per MOT
line, in the same order, ``frame,id,track_id,revealed,tag_id,confidence`` (``frame``
and ``id`` as in the MOT file; ``revealed`` 1 where the opt-in video shows the person,
``tag_id`` the tag they were matched to, empty when masked; ``confidence`` from
``identities.csv``, empty for a tracklet row ``identities.csv`` lacks). The MOT file itself
stays plain MOTChallenge 2015, which MOT16's ``class``/``visibility`` columns would break
(they sit where 2015 has the world ``x, y``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from optincam.io.csvio import write_csv_columns, write_text_atomic
from optincam.io.errors import InputFileError
from optincam.io.tables import Identities, Tracklets

__all__ = ["MotRows", "export_mot", "identities_path", "mot_lines", "read_mot"]


@dataclass(frozen=True)
class MotRows:
    """The rows of a MOTChallenge file.

    Attributes:
        frame: (N,) 1-based frame.
        id: (N,) object id.
        box: (N, 4) ``bb_left, bb_top, bb_width, bb_height``.
        conf: (N,) confidence.
        xyz: (N, 3) world position (``-1`` where none).
    """

    frame: np.ndarray
    id: np.ndarray
    box: np.ndarray
    conf: np.ndarray
    xyz: np.ndarray


def identities_path(out: str | Path) -> Path:
    """Where the identities file of the MOT file ``out`` goes: ``OUT.identities.csv``."""
    out = Path(out)
    return out.with_name(f"{out.stem if out.suffix == '.txt' else out.name}.identities.csv")


def _num(v: float, digits: int) -> str:
    s = f"{v:.{digits}f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def _order(tr: Tracklets, path: Path) -> np.ndarray:
    if len(tr) and int(tr.track_id.min()) < 0:
        raise InputFileError(path, f"column 'track_id': negative id {int(tr.track_id.min())}"
                                   " (MOTChallenge ids are track_id + 1, must be positive)")
    return np.lexsort((tr.track_id, tr.frame))


def mot_lines(tracklets: Tracklets) -> list[str]:
    """The MOTChallenge 2015 lines of ``tracklets``, in the order given."""
    lines = []
    for f, tid, b, s, xy in zip(tracklets.frame.tolist(), tracklets.track_id.tolist(),
                                tracklets.xyxy.tolist(), tracklets.score.tolist(),
                                tracklets.xy_world_m.tolist(), strict=True):
        has_xy = all(np.isfinite(xy))
        wx, wy = (xy if has_xy else (-1.0, -1.0))
        lines.append(",".join([
            str(f + 1), str(tid + 1), _num(b[0], 2), _num(b[1], 2), _num(b[2] - b[0], 2),
            _num(b[3] - b[1], 2), _num(s, 4), _num(wx, 4), _num(wy, 4), "-1"]))
    return lines


def export_mot(run_dir: str | Path, out: str | Path, *, identities: bool = False
               ) -> tuple[Path, Path | None, int]:
    """Write ``RUN_DIR/tracklets.csv`` as a MOTChallenge 2015 file.

    Args:
        run_dir: An ``optincam run`` output folder.
        out: The MOT text file to write (atomically).
        identities: Also write ``OUT.identities.csv`` from ``RUN_DIR/identities.csv``.

    Returns:
        The MOT file, the identities file (or None) and the number of lines.

    Raises:
        InputFileError: A missing or malformed ``tracklets.csv`` / ``identities.csv``.
    """
    run_dir, out = Path(run_dir), Path(out)
    tr_path = run_dir / "tracklets.csv"
    tr = Tracklets.from_csv(tr_path)
    tr = tr.select(_order(tr, tr_path))
    ident = None
    if identities:
        ident = Identities.from_csv(run_dir / "identities.csv")
    lines = mot_lines(tr)
    write_text_atomic(out, "".join(line + "\n" for line in lines))
    if ident is None:
        return out, None, len(lines)
    index = {(int(f), int(t)): i for i, (f, t) in
             enumerate(zip(ident.frame.tolist(), ident.track_id.tolist(), strict=True))}
    rows = [index.get((int(f), int(t))) for f, t in
            zip(tr.frame.tolist(), tr.track_id.tolist(), strict=True)]
    tag = np.array(["" if r is None else ident.tag_id[r] for r in rows], dtype=object)
    conf = np.array([np.nan if r is None else ident.confidence[r] for r in rows], dtype=float)
    side = write_csv_columns(identities_path(out), {
        "frame": tr.frame + 1, "id": tr.track_id + 1, "track_id": tr.track_id,
        "revealed": (tag != "").astype(np.int64), "tag_id": tag, "confidence": conf},
        {"confidence": "%.4f"})
    return out, side, len(lines)


def read_mot(path: str | Path) -> MotRows:
    """Read a MOTChallenge file (10 columns, MOT15; 9, MOT16/17 results, read with
    ``z = -1``; a header-free CSV).

    Raises:
        InputFileError: Naming the line and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "MOT file not found")
    rows = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        cells = [c.strip() for c in line.split(",")]
        if len(cells) not in (9, 10):
            raise InputFileError(path, f"{len(cells)} fields, MOTChallenge has 9 or 10", n)
        try:
            v = [float(c) for c in cells]
        except ValueError:
            raise InputFileError(path, "a field is not a number", n) from None
        rows.append(v + [-1.0] * (10 - len(v)))
    a = np.array(rows, dtype=float).reshape(-1, 10)
    return MotRows(frame=a[:, 0].astype(np.int64), id=a[:, 1].astype(np.int64),
                   box=a[:, 2:6], conf=a[:, 6], xyz=a[:, 7:10])
