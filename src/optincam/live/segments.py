"""The masked video of ``optincam live``, written in segments.

Each segment is ``segments/masked_NNNNNN.mp4`` with, beside it, its frames' times
(``masked_NNNNNN_frames.csv``, the spec's ``frames.csv`` of that video: ``frame`` is the
frame's number in the segment, ``t_s`` its time on the session clock; a live camera drops
frames, so the times say when each written frame was taken) and its identity rows
(``identities_NNNNNN.csv``, the spec's ``identities.csv``, with the segment's frame
numbers): each segment is a self-contained masked video with its decisions. A segment is
written under a temporary name and renamed when it is complete, its CSVs first, the video
last: a crash loses at most the segment being written, and every ``masked_*.mp4`` present
is whole and has its two CSVs. At the end, ``identities.csv`` in the output folder holds
all the rows, numbered by the session's frame numbers (the capture order, dropped frames
included, so gaps mean drops).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from optincam.io.tables import Frames, Identities

__all__ = ["SegmentWriter", "segment_files"]


def segment_files(out_dir: str | Path) -> list[Path]:
    """The complete segments' videos in ``out_dir/segments``, in order."""
    return sorted((Path(out_dir) / "segments").glob("masked_[0-9]*.mp4"))


class SegmentWriter:
    """Writes emitted frames into segments of ``segment_s`` seconds (module docstring).

    Args:
        out_dir: The session's output folder (``segments/`` is made in it).
        segment_s: Segment length, seconds of frame time.
        fps: The rate written into each video's header (the camera's nominal rate; the
            frames CSV has the true times).
    """

    def __init__(self, out_dir: str | Path, segment_s: float, fps: float) -> None:
        self.dir = Path(out_dir) / "segments"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.segment_s = float(segment_s)
        self.fps = float(fps) if fps and np.isfinite(fps) and fps > 0 else 10.0
        self.n_segments = 0
        self.frames_written = 0
        self._writer = None
        self._t0: float | None = None
        self._index: list[int] = []
        self._times: list[float] = []
        self._ids: list[Identities] = []
        self._all_ids: list[Identities] = []

    def _name(self, stem: str, k: int, suffix: str) -> Path:
        return self.dir / f"{stem}_{k:06d}{suffix}"

    def _open(self, image: np.ndarray, t_s: float) -> None:
        from optincam.masking.masker import open_writer

        part = self._name(".masked", self.n_segments, ".part.mp4")
        self._writer = open_writer(part, self.fps, (image.shape[1], image.shape[0]))
        self._t0 = t_s

    def write(self, image: np.ndarray, t_s: float, index: int, identities: Identities
              ) -> None:
        """Append one masked frame (and its identity rows) to the current segment."""
        if self._writer is not None and self._t0 is not None \
                and t_s - self._t0 >= self.segment_s - 1e-9:
            self.close_segment()
        if self._writer is None:
            self._open(image, t_s)
        self._writer.write(image)
        self._index.append(int(index))
        self._times.append(float(t_s))
        self._ids.append(identities)
        self.frames_written += 1

    def close_segment(self) -> Path | None:
        """Finish the current segment (its files renamed into place); None: none open."""
        if self._writer is None:
            return None
        k = self.n_segments
        self._writer.release()
        self._writer = None
        n = len(self._index)
        Frames(frame=np.arange(n), t_s=np.asarray(self._times)).to_csv(
            self._name("masked", k, "_frames.csv"))
        ids = Identities.concat(self._ids) if self._ids else _no_identities()
        local = np.searchsorted(np.asarray(self._index), ids.frame)  # session -> segment
        Identities(frame=local, t_s=ids.t_s, track_id=ids.track_id, xyxy=ids.xyxy,
                   tag_id=ids.tag_id, confidence=ids.confidence, extra=dict(ids.extra)
                   ).to_csv(self._name("identities", k, ".csv"))
        self._all_ids.append(ids)
        video = self._name("masked", k, ".mp4")
        part = self._name(".masked", k, ".part.mp4")
        _sync_or_fail(part, n)
        part.replace(video)
        self.n_segments += 1
        self._index, self._times, self._ids = [], [], []
        return video

    def close(self, out_dir: str | Path) -> Identities:
        """Finish the last segment and write ``out_dir/identities.csv`` (all rows)."""
        self.close_segment()
        ids = Identities.concat(self._all_ids) if self._all_ids else _no_identities()
        ids.to_csv(Path(out_dir) / "identities.csv")
        return ids


def _sync_or_fail(path: Path, n_frames: int) -> None:
    """Flush ``path`` to the disk before it is renamed into place (a power cut then leaves
    no empty "whole" segment); an empty file for frames written is an error (OpenCV's
    writer fails silently on a full disk)."""
    import os

    size = path.stat().st_size if path.exists() else 0
    if n_frames and size == 0:
        raise OSError(f"{path}: the segment's video was not written (is the disk full?)")
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def _no_identities() -> Identities:
    return Identities(frame=np.zeros(0, np.int64), t_s=np.zeros(0), track_id=np.zeros(0, np.int64),
                      xyxy=np.zeros((0, 4)), tag_id=np.zeros(0, dtype=str),
                      confidence=np.zeros(0))
