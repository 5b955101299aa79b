"""The video of a run, decoded once: frames decoded ahead in a reader thread
(:func:`prefetched`), kept in memory for masking where they fit (:class:`FrameStore`),
and the image detector run over them (:func:`detect_video_frames`).

The video is decoded once for detection (in a reader thread, overlapping the detector)
and, when it fits in memory, its frames are kept for masking, which then neither decodes
the video again for the median background nor for compositing; the masked frames are
encoded in a writer thread. Where the frames do not fit, only the background samples
are kept and masking decodes the video once more (``render_masked``).
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from optincam.io.errors import DetectorError
from optincam.io.tables import Detections, Frames

if TYPE_CHECKING:
    from collections.abc import Callable

    from optincam.vision.detectors import Detector

    Progress = Callable[[str, float], None]

__all__ = ["FRAME_CACHE_MAX_BYTES", "PREFETCH_FRAMES", "FrameStore", "decode_into",
           "detect_video_frames", "prefetched"]

#: Most bytes of decoded frames kept in memory between detection and masking (also at
#: most half of the memory free when the run starts).
FRAME_CACHE_MAX_BYTES = 2 * 2**30
#: Frames decoded ahead of the detector / queued for the encoder.
PREFETCH_FRAMES = 8

_END = object()


def _free_memory_bytes() -> int | None:
    """Free physical memory in bytes, or None where the platform cannot tell."""
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def prefetched(items: Iterator, depth: int = PREFETCH_FRAMES) -> Iterator:
    """Iterate ``items`` in a background thread, up to ``depth`` items ahead.

    OpenCV releases the GIL while decoding, so decoding overlaps the consumer's work.
    Exceptions of the producer are raised in the consumer; a consumer that stops early
    stops the producer (and closes ``items``).
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()

    def put(item: object) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for item in items:
                if not put(item):
                    break
            else:
                put(_END)
        except BaseException as e:  # noqa: BLE001 (handed to the consumer)
            put(_ProducerError(e))
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()

    thread = threading.Thread(target=work, name="optincam-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is _END:
                return
            if isinstance(item, _ProducerError):
                raise item.error
            yield item
    finally:
        stop.set()
        thread.join()


@dataclass(frozen=True)
class _ProducerError:
    error: BaseException


class FrameStore:
    """Decoded frames kept for masking: all of them while they fit the memory budget,
    and always the frames sampled for the median background.

    Args:
        n_frames: Frames of the recording (rows of ``frames.csv``).
        n_samples: Background frames, evenly spaced (``MaskingConfig.background_frames``).
        max_bytes: Memory budget for all frames; None: ``FRAME_CACHE_MAX_BYTES`` and at
            most half the free memory.
    """

    def __init__(self, n_frames: int, n_samples: int, max_bytes: int | None = None) -> None:
        from optincam.masking.background import sample_indices

        if max_bytes is None:
            free = _free_memory_bytes()
            max_bytes = FRAME_CACHE_MAX_BYTES if free is None else \
                min(FRAME_CACHE_MAX_BYTES, free // 2)
        self.n_frames = int(n_frames)
        self.max_bytes = int(max_bytes)
        self.sample_rows = sample_indices(self.n_frames, n_samples)
        self._wanted = set(self.sample_rows.tolist())
        self.frames: list[np.ndarray] | None = []
        self.samples: dict[int, np.ndarray] = {}
        self.rows_seen = 0

    def add(self, row: int, image: np.ndarray) -> None:
        """Keep frame ``row`` (rows arrive in order, from 0)."""
        self.rows_seen = row + 1
        if row in self._wanted:
            self.samples[row] = image
        if self.frames is not None:
            if image.nbytes * self.n_frames > self.max_bytes:
                self.frames = None
            else:
                self.frames.append(image)

    @property
    def complete(self) -> bool:
        """True when every decoded frame is kept (masking needs no second decode)."""
        return self.frames is not None and self.rows_seen > 0


def decode_into(store: FrameStore, video_path: Path, frames: Frames) -> None:
    """Decode the video (in a reader thread) into ``store``."""
    from optincam.vision.tracking import read_video_frames

    for row, _, img in prefetched(read_video_frames(video_path, frames)):
        store.add(row, img)


def detect_video_frames(detector: Detector, video_path: Path, frames: Frames,
                        store: FrameStore | None = None, progress: Progress | None = None,
                        details: dict[str, float] | None = None, every: int = 1
                        ) -> Detections:
    """Run an image detector over the video (every ``every``-th frame: rows ``0, every,
    2 every, ...``), decoding in a reader thread.

    Args:
        detector: The detector (``needs_image``).
        video_path: The video.
        frames: The recording's frames (frame ``i`` of the video is row ``i``).
        store: Where to keep the decoded frames for masking (None: not kept).
        progress: Called with ``("person_tracking", fraction)``.
        details: Gets ``detect_s`` (time in the detector) and ``decode_wait_s`` (time
            waiting for decoded frames).

    Returns:
        All frames' detections (as ``vision.tracking.detect_video``).
    """
    from optincam.vision.tracking import read_video_frames

    parts: list[Detections] = []
    n = max(len(frames), 1)
    t_det = 0.0
    t0 = time.perf_counter()
    for row, f, img in prefetched(read_video_frames(video_path, frames)):
        if store is not None:
            store.add(row, img)
        if row % every:
            continue
        t1 = time.perf_counter()
        try:
            d = detector.detect(img, f)
        except Exception as e:  # noqa: BLE001 (any detector's failure, named)
            raise DetectorError(f"the detector failed on frame {f} (row {row} of "
                                f"frames.csv): {type(e).__name__}: {e}") from e
        t_det += time.perf_counter() - t1
        if len(d):
            parts.append(d)
        if progress is not None:
            progress("person_tracking", (row + 1) / n)
    if details is not None:
        details["detect_s"] = t_det
        details["decode_wait_s"] = time.perf_counter() - t0 - t_det
    return Detections.concat(parts) if parts else Detections.empty()
