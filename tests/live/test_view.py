"""The browser live view: real HTTP over loopback, and the page in headless Chromium."""

from __future__ import annotations

import json
import re
import shutil
import socket
import subprocess
import threading
import time
import urllib.error
import urllib.request
from html.parser import HTMLParser
from http.client import HTTPResponse
from pathlib import Path

import cv2
import numpy as np
import pytest

from optincam.live.view import LiveView

LEFT_BGR = (200, 40, 20)
RIGHT_BGR = (30, 180, 220)
FPS = 12.5
NO_CHROMIUM = ("no Chromium: install Debian's chromium (apt-get install chromium) for the "
               "live-view browser test")


@pytest.fixture
def view():
    v = LiveView(jpeg_quality=90)
    v.start()
    yield v
    v.stop()


def _get(url: str, timeout: float = 5.0) -> tuple[int, dict[str, str], bytes]:
    """(status, headers with lower-case names, body) of one GET; HTTP errors included."""
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, {k.lower(): v for k, v in r.headers.items()}, r.read()
    except urllib.error.HTTPError as e:
        return e.code, {k.lower(): v for k, v in e.headers.items()}, e.read()


def _pattern(w: int = 64, h: int = 48) -> np.ndarray:
    """(h, w, 3) BGR: the left half LEFT_BGR, the right half RIGHT_BGR."""
    f = np.empty((h, w, 3), np.uint8)
    f[:, : w // 2] = LEFT_BGR
    f[:, w // 2 :] = RIGHT_BGR
    return f


def _solid(bgr: tuple[int, int, int], w: int = 64, h: int = 48) -> np.ndarray:
    return np.full((h, w, 3), bgr, np.uint8)


def _scene_state(frame: int = 7) -> dict:
    """A session state with 2 tags and 3 people (1 revealed), every value finite."""
    return {
        "t_s": frame / FPS, "frame": frame, "fps": FPS, "dropped_frames": 2, "delay_s": 1.5,
        "tags": [{"tag_id": "T1", "x_m": 1.0, "y_m": 2.0},
                 {"tag_id": "T2", "x_m": -2.0, "y_m": 4.5}],
        "people": [{"track_id": 11, "x_m": 1.1, "y_m": 2.1, "revealed": True, "tag_id": "T1"},
                   {"track_id": 12, "x_m": 0.0, "y_m": 5.0, "revealed": False, "tag_id": ""},
                   {"track_id": 13, "x_m": 3.0, "y_m": 6.0, "revealed": False, "tag_id": ""}],
        "anchor_xy_m": [0.0, 0.0], "camera_xy_m": [0.5, -1.0],
    }


def test_frame_and_state_before_and_after_publish(view, capfd):
    status, _, body = _get(view.url + "frame.jpg")
    assert status == 503 and body
    status, _, body = _get(view.url + "state.json")
    assert status == 200 and json.loads(body) == {}

    nan = float("nan")
    state = _scene_state()
    state.update(delay_s=nan, fps=np.float64(FPS), frame=np.int64(7), camera_xy_m=[nan, 1.0])
    state["people"][1]["x_m"] = nan
    view.publish(_pattern(), state)

    status, headers, body = _get(view.url + "frame.jpg?n=1")
    assert status == 200
    assert headers["content-type"] == "image/jpeg"
    assert headers["cache-control"] == "no-store"
    img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == (48, 64, 3)
    for cols, bgr in ((slice(4, 28), LEFT_BGR), (slice(36, 60), RIGHT_BGR)):
        mean = img[4:44, cols].reshape(-1, 3).mean(axis=0)
        assert np.allclose(mean, bgr, atol=10), (mean, bgr)

    status, headers, body = _get(view.url + "state.json")
    assert status == 200 and headers["content-type"] == "application/json"
    assert b"NaN" not in body
    expected = _scene_state()
    expected.update(delay_s=None, camera_xy_m=[None, 1.0])
    expected["people"][1]["x_m"] = None
    assert json.loads(body) == expected

    assert _get(view.url + "nothing-here")[0] == 404
    assert _get(view.url + "frame.jpg/more")[0] == 404
    assert capfd.readouterr().err == "", "the server logs requests to stderr"


def test_page_is_self_contained(view):
    status, headers, body = _get(view.url)
    assert status == 200 and headers["content-type"].startswith("text/html")
    page = body.decode()
    for needle in ('<img id="stream"', '<svg id="map"', '<div id="status"', "/frame.jpg?n=",
                   "/state.json", "framesLoaded", "statesLoaded"):
        assert needle in page, needle
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", page)
    assert "<link" not in page and "@import" not in page and "<script src" not in page


def test_publish_without_frame_keeps_the_frame(view):
    view.publish(_solid((0, 0, 255)), {"frame": 1})
    view.publish(None, {"frame": 2})
    status, _, body = _get(view.url + "frame.jpg")
    assert status == 200
    img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
    assert np.allclose(img.reshape(-1, 3).mean(axis=0), (0, 0, 255), atol=10)
    assert json.loads(_get(view.url + "state.json")[2]) == {"frame": 2}


def _read_part(resp: HTTPResponse) -> bytes | None:
    """One JPEG part of the MJPEG stream; None where the stream ended."""
    line = resp.readline()
    while line in (b"\r\n", b"\n"):
        line = resp.readline()
    if not line:
        return None
    assert line.strip() == b"--frame", line
    headers = {}
    while (h := resp.readline()) not in (b"\r\n", b"\n"):
        if not h:
            return None
        name, _, value = h.decode().partition(":")
        headers[name.strip().lower()] = value.strip()
    assert headers["content-type"] == "image/jpeg"
    data = resp.read(int(headers["content-length"]))
    return data if len(data) == int(headers["content-length"]) else None


def test_mjpeg_stream_sends_new_frames_and_ends_on_stop():
    view = LiveView()
    view.start()
    colours = [(255, 0, 0), (0, 255, 0), (0, 0, 255)]
    resp = urllib.request.urlopen(view.url + "stream.mjpg", timeout=5)
    assert resp.headers["Content-Type"] == "multipart/x-mixed-replace; boundary=frame"
    parts: list[bytes] = []

    def read_all() -> None:
        while (part := _read_part(resp)) is not None:
            parts.append(part)

    reader = threading.Thread(target=read_all, daemon=True)
    reader.start()
    for i, c in enumerate(colours):
        time.sleep(0.2)
        view.publish(_solid(c), {"frame": i})
    deadline = time.monotonic() + 3.0
    while len(parts) < len(colours) and time.monotonic() < deadline:
        time.sleep(0.02)

    t0 = time.monotonic()
    view.stop()
    assert time.monotonic() - t0 < 1.0
    reader.join(timeout=2.0)
    assert not reader.is_alive(), "the MJPEG stream did not end on stop()"
    resp.close()

    assert len(parts) >= 2 and len(set(parts)) == len(parts), len(parts)
    seen = set()
    for part in parts:
        img = cv2.imdecode(np.frombuffer(part, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape == (48, 64, 3)
        mean = img.reshape(-1, 3).mean(axis=0)
        seen.add(min(range(3), key=lambda k: np.abs(mean - colours[k]).sum()))
    assert len(seen) == len(parts)


def test_stop_is_prompt_idempotent_and_frees_the_port():
    view = LiveView()
    view.stop()  # before start: nothing to do
    view = LiveView()
    view.start()
    port = int(view.url.rsplit(":", 1)[1].strip("/"))
    idle = socket.create_connection(("127.0.0.1", port), timeout=2)  # sends nothing
    t0 = time.monotonic()
    view.stop()
    view.stop()
    assert time.monotonic() - t0 < 1.0
    idle.close()
    with pytest.raises(RuntimeError):
        view.start()
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))


class _PageFacts(HTMLParser):
    """What the dumped DOM shows: the body's data attributes, the map's circles, the status."""

    def __init__(self) -> None:
        super().__init__()
        self.body: dict[str, str] = {}
        self.circles: list[dict[str, str]] = []
        self.status = ""
        self._in_svg = False
        self._in_status = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        if tag == "body":
            self.body = a
        elif tag == "svg" and a.get("id") == "map":
            self._in_svg = True
        elif tag == "circle" and self._in_svg:
            self.circles.append(a)
        self._in_status = tag == "div" and a.get("id") == "status"

    def handle_endtag(self, tag: str) -> None:
        if tag == "svg":
            self._in_svg = False
        self._in_status = False

    def handle_data(self, data: str) -> None:
        if self._in_status:
            self.status += data


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if path := shutil.which(name):
            return path
    return None


def _dump_dom(binary: str, url: str, profile: Path) -> _PageFacts:
    """The page's DOM after 4 s of (virtual) time in headless Chromium."""
    args = [binary, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
            "--no-first-run", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", "--no-proxy-server", f"--user-data-dir={profile}",
            "--virtual-time-budget=4000", "--dump-dom", url]
    r = subprocess.run(args, capture_output=True, text=True, timeout=60,
                       stdin=subprocess.DEVNULL)
    facts = _PageFacts()
    facts.feed(r.stdout)
    return facts


def _loaded(facts: _PageFacts) -> bool:
    b = facts.body
    return (int(b.get("data-frames-loaded", "0") or 0) >= 1
            and int(b.get("data-states-loaded", "0") or 0) >= 1)


def test_page_in_headless_chromium(view, tmp_path):
    binary = _chromium()
    if binary is None:
        pytest.skip(NO_CHROMIUM)
    done = threading.Event()

    def publish_forever() -> None:
        k = 0
        while not done.is_set():
            frame = _pattern(320, 240)
            frame[100:140, (5 * k) % 280 : (5 * k) % 280 + 40] = (0, 0, 255)
            view.publish(frame, _scene_state(k))
            k += 1
            done.wait(0.05)

    publisher = threading.Thread(target=publish_forever, daemon=True)
    publisher.start()
    try:
        facts = _PageFacts()
        for attempt in range(2):  # Chromium, rarely, gives back a page that has not run yet
            try:
                facts = _dump_dom(binary, view.url, tmp_path / f"profile{attempt}")
            except subprocess.TimeoutExpired:
                continue
            if _loaded(facts):
                break
    finally:
        done.set()
        publisher.join(timeout=2)

    assert _loaded(facts), facts.body
    tags = [c for c in facts.circles if c.get("class") == "tag"]
    assert sorted(c["data-tag-id"] for c in tags) == ["T1", "T2"]
    people = [c for c in facts.circles if c.get("class", "").split()[:1] == ["person"]]
    assert sorted(c["data-track-id"] for c in people) == ["11", "12", "13"]
    revealed = [c for c in people if "revealed" in c["class"].split()]
    assert [c["data-track-id"] for c in revealed] == ["11"]
    assert all("masked" in c["class"].split() for c in people if c not in revealed)
    assert f"{FPS} fps" in facts.status, facts.status
    assert "tags 2" in facts.status and "people 3 (1 shown)" in facts.status, facts.status
