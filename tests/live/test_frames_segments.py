"""FrameSource (file replay paced and unpaced, stale frames dropped) and SegmentWriter
(whole segments with their CSVs; a crash loses only the open one)."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from optincam.io.errors import InputFileError
from optincam.io.tables import Frames, Identities
from optincam.live.frames import FrameSource, is_device
from optincam.live.segments import SegmentWriter, segment_files


def _video(path, n=20, fps=10.0, size=(64, 48)):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    for i in range(n):
        img = np.zeros((size[1], size[0], 3), np.uint8)
        img[:, :, 1] = 8 * i  # the frame number, readable after compression
        w.write(img)
    w.release()
    return path


def _number(img) -> int:
    return int(round(float(np.median(img[:, :, 1])) / 8))


def test_unpaced_file_gives_every_frame_with_its_time(tmp_path):
    src = FrameSource(str(_video(tmp_path / "v.mp4")), clock=lambda: 0.0, pace=False)
    src.start()
    got = []
    while (fr := src.read(2.0)) is not None or not src.finished:
        if fr is not None:
            got.append(fr)
            time.sleep(0.01)  # a slow consumer: unpaced, nothing is dropped
    src.stop()
    assert [f.index for f in got] == list(range(20))
    assert [_number(f.image) for f in got] == list(range(20))
    np.testing.assert_allclose([f.t_s for f in got], np.arange(20) * 0.1, atol=1e-6)
    assert src.dropped == 0


@pytest.mark.parametrize("max_queue", [1, 3])
def test_paced_replay_drops_the_oldest_beyond_the_queue(tmp_path, max_queue):
    t0 = time.monotonic()
    clock = lambda: time.monotonic() - t0  # noqa: E731
    src = FrameSource(str(_video(tmp_path / "v.mp4", n=30)), clock, pace=True,
                      max_queue=max_queue)
    src.start()
    got, behind = [], []
    while (fr := src.read(2.0)) is not None or not src.finished:
        if fr is not None:
            got.append(fr)
            # the newest frame released by now is frame floor(clock / 0.1)
            behind.append(min(int(clock() / 0.1), 29) - fr.index)
            time.sleep(0.35)  # slower than the 10 fps the file plays at
    src.stop()
    idx = [f.index for f in got]
    assert idx == sorted(idx) and len(idx) < 30
    assert src.dropped == 30 - len(got) and src.captured == 30
    assert max(behind) <= max_queue + 1  # the queue, and a frame of scheduling slack
    assert [_number(f.image) for f in got] == idx


def test_a_recording_folder_replays_at_its_frames_csv_times(tmp_path):
    """The container says 25 fps, frames.csv 0.1 s steps for 12 of its 20 frames (the
    recording's clock, which its uwb.csv shares): the folder's times win, and its frames
    end where frames.csv does."""
    _video(tmp_path / "video.mp4", n=20, fps=25.0)
    Frames(frame=np.arange(12), t_s=0.1 * np.arange(12) + 3.0).to_csv(tmp_path / "frames.csv")
    src = FrameSource(str(tmp_path), clock=lambda: 0.0, pace=False)
    src.start()
    got = []
    while (fr := src.read(2.0)) is not None or not src.finished:
        if fr is not None:
            got.append(fr)
    src.stop()
    np.testing.assert_allclose([f.t_s for f in got], 0.1 * np.arange(12) + 3.0)
    assert [_number(f.image) for f in got] == list(range(12))
    assert src.nominal_fps == pytest.approx(10.0)
    # the recording's video named alone is still the recording's: frames.csv's times
    alone = FrameSource(str(tmp_path / "video.mp4"), clock=lambda: 0.0, pace=False)
    assert alone.nominal_fps == pytest.approx(10.0)
    alone.start()
    first = alone.read(2.0)
    alone.stop()
    assert first.t_s == pytest.approx(3.0)
    # a video outside a recording keeps the container's times
    (tmp_path / "other").mkdir()
    _video(tmp_path / "other" / "clip.mp4", n=5, fps=25.0)
    clip = FrameSource(str(tmp_path / "other" / "clip.mp4"), clock=lambda: 0.0, pace=False)
    assert clip.nominal_fps == pytest.approx(25.0)
    clip.stop()


def test_a_network_stream_is_read_live_and_a_stall_is_an_error():
    """An MJPEG stream over HTTP (the live view's own) is a device: its frames are
    stamped on arrival; when the stream goes away, reading fails with its address."""
    from optincam.live.view import LiveView

    view = LiveView()
    view.start()
    stop = threading.Event()

    def publish() -> None:
        i = 0
        while not stop.is_set():
            view.publish(np.full((48, 64, 3), (8 * i) % 256, np.uint8), {"i": i})
            i += 1
            time.sleep(0.05)

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    t0 = time.monotonic()
    src = FrameSource(view.url + "stream.mjpg", lambda: time.monotonic() - t0,
                      stall_timeout_s=1.0)
    assert src.device
    src.start()
    got = [fr for _ in range(15) if (fr := src.read(2.0)) is not None]
    stop.set()
    th.join()
    view.stop()
    assert len(got) >= 10 and got[0].image.shape == (48, 64, 3)
    t = np.array([f.t_s for f in got])
    assert (np.diff(t) >= 0).all() and t[-1] > t[0]  # stamped on arrival, in order
    assert len({int(f.image.mean()) for f in got}) > 3  # distinct frames, not a repeat
    with pytest.raises(OSError, match="stream.mjpg"):
        for _ in range(40):
            src.read(0.2)
    src.stop()


def test_missing_video_is_an_input_error(tmp_path):
    with pytest.raises(InputFileError, match="not found"):
        FrameSource(str(tmp_path / "none.mp4"), clock=lambda: 0.0)
    (tmp_path / "bad.mp4").write_bytes(b"not a video")
    with pytest.raises(InputFileError, match="cannot open"):
        FrameSource(str(tmp_path / "bad.mp4"), clock=lambda: 0.0)
    assert is_device("0") and is_device("rtsp://h/s") and not is_device("a/video.mp4")
    assert is_device("/dev/v4l/by-id/usb-cam-video-index0")  # a stable camera name


def _ids(index: int, t: float) -> Identities:
    return Identities(frame=np.array([index]), t_s=np.array([t]), track_id=np.array([1]),
                      xyxy=np.array([[1.0, 2.0, 10.0, 20.0]]),
                      tag_id=np.array(["A" if index % 2 else ""]), confidence=np.array([0.5]))


def _write(w: SegmentWriter, n: int, dt: float = 0.1) -> None:
    for i in range(n):
        img = np.full((48, 64, 3), i % 255, np.uint8)
        w.write(img, i * dt, i, _ids(i, i * dt))


def test_segments_are_whole_with_their_frames_and_identities(tmp_path):
    w = SegmentWriter(tmp_path, segment_s=1.0, fps=10.0)
    _write(w, 25)
    ids = w.close(tmp_path)
    files = segment_files(tmp_path)
    assert [f.name for f in files] == [f"masked_{k:06d}.mp4" for k in range(3)]
    counts = []
    for k, f in enumerate(files):
        cap = cv2.VideoCapture(str(f))
        n = 0
        while cap.read()[0]:
            n += 1
        fr = Frames.from_csv(tmp_path / "segments" / f"masked_{k:06d}_frames.csv")
        seg_ids = Identities.from_csv(tmp_path / "segments" / f"identities_{k:06d}.csv")
        assert n == len(fr) == len(seg_ids)
        assert seg_ids.frame.tolist() == list(range(n))  # the segment's own numbers
        np.testing.assert_allclose(fr.t_s, (np.arange(n) + 10 * k) * 0.1, atol=1e-6)
        counts.append(n)
    assert counts == [10, 10, 5]
    back = Identities.from_csv(tmp_path / "identities.csv")
    assert len(back) == len(ids) == 25
    assert back.tag_id.tolist() == ["A" if i % 2 else "" for i in range(25)]
    assert back.frame.tolist() == list(range(25))  # the session's numbers


def test_a_crash_loses_only_the_open_segment(tmp_path):
    w = SegmentWriter(tmp_path, segment_s=1.0, fps=10.0)
    _write(w, 15)  # one whole segment, one open
    del w  # the process dies: nothing is closed
    files = segment_files(tmp_path)
    assert [f.name for f in files] == ["masked_000000.mp4"]
    assert (tmp_path / "segments" / "masked_000000_frames.csv").is_file()
    assert len(Identities.from_csv(tmp_path / "segments" / "identities_000000.csv")) == 10
    assert not (tmp_path / "identities.csv").exists()
