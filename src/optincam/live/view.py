"""The browser live view of ``optincam live``: the masked stream and a map of tags and people.

:class:`LiveView` runs a small HTTP server (stdlib :class:`http.server.ThreadingHTTPServer`
in a daemon thread) with these routes:

- ``/``: one self-contained HTML page (inline CSS and JS, nothing fetched from elsewhere):
  the masked stream on the left, refreshed from ``/frame.jpg`` about 10 times a second, a
  map of tags, people, the anchor and the camera on the right (inline SVG, redrawn from
  ``/state.json`` about 5 times a second) and a status line.
- ``/frame.jpg``: the latest published frame as JPEG (503 before the first one).
- ``/stream.mjpg``: the published frames as an MJPEG stream
  (``multipart/x-mixed-replace; boundary=frame``) for VLC, ffplay and other tools; each new
  frame is sent once (a slow client skips to the latest); the stream ends on :meth:`stop`.
- ``/state.json``: the latest state that the session published (``{}`` before the first);
  NaN and infinities are written as ``null``.
- anything else: 404.

Privacy: the view serves only what :meth:`LiveView.publish` was given. The session passes
it frames that are already masked; the view never receives raw camera frames and keeps no
history (only the latest frame and state). It binds to 127.0.0.1 by default, so only this
machine can see it; serving on ``0.0.0.0`` (or any other non-loopback address) exposes the
masked stream and the positions of the tags and people to the network, to anyone who can
reach the port, without authentication or encryption.

The server is quiet: it writes no per-request log lines to stderr.
"""

from __future__ import annotations

import json
import logging
import math
import socket
import threading
from collections.abc import Callable, Iterator
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from types import TracebackType
from typing import Any
from urllib.parse import urlsplit

import cv2
import numpy as np

log = logging.getLogger(__name__)

BOUNDARY = "frame"
"""The MJPEG stream's multipart boundary."""

_POLL_S = 0.05  # how often the server loop looks for stop(): bounds how long stop() takes
_STREAM_WAIT_S = 1.0  # an MJPEG stream re-checks for a new frame or stop() at least this often
_CLIENT_TIMEOUT_S = 30.0  # a client that sends nothing (or reads nothing) this long is dropped

PAGE_HTML = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>optincam live</title>
<style>
  html, body { margin: 0; background: #15171a; color: #d8dadd;
               font: 14px/1.4 system-ui, sans-serif; }
  header { padding: 6px 12px; border-bottom: 1px solid #2c3036; display: flex;
           gap: 16px; align-items: baseline; flex-wrap: wrap; }
  header h1 { font-size: 16px; margin: 0; }
  header a { color: #8ab4f8; }
  #status { font-family: ui-monospace, monospace; white-space: pre-wrap; }
  main { display: flex; gap: 12px; padding: 12px; align-items: flex-start; flex-wrap: wrap; }
  #left { flex: 3 1 480px; min-width: 320px; }
  #right { flex: 2 1 320px; min-width: 280px; }
  #stream { display: block; width: 100%; background: #000; min-height: 120px; }
  #stream.waiting { visibility: hidden; }
  #nostream { color: #999; padding: 8px 0; display: none; }
  #left.waiting #nostream { display: block; }
  #map { display: block; width: 100%; height: auto; background: #1d2025;
         border: 1px solid #2c3036; }
  #map .grid { stroke: #2f343b; stroke-width: 1; }
  #map .axis { stroke: #4a515b; stroke-width: 1.5; }
  #map .label { fill: #7c8591; font-size: 11px; }
  #map .name { fill: #d8dadd; font-size: 12px; }
  #map .tag { fill: #f5a524; stroke: #fff; stroke-width: 1; }
  #map .person.revealed { fill: #34c77b; stroke: #fff; stroke-width: 1.5; }
  #map .person.masked { fill: #6b7280; stroke: #9ca3af; stroke-width: 1; }
  #map .link { stroke: #34c77b; stroke-width: 1.5; stroke-dasharray: 4 3; }
  #map .anchor { fill: #8ab4f8; }
  #map .camera { fill: #e879f9; }
  #legend { color: #9ca3af; font-size: 12px; padding-top: 4px; }
  #legend span { margin-right: 12px; }
  .dot { display: inline-block; width: 10px; height: 10px; border-radius: 50%;
         vertical-align: -1px; margin-right: 4px; }
</style>
</head>
<body data-frames-loaded="0" data-states-loaded="0">
<header>
  <h1>optincam live</h1>
  <div id="status">waiting for the session&hellip;</div>
  <a href="/stream.mjpg">MJPEG stream</a>
</header>
<main>
  <div id="left" class="waiting">
    <img id="stream" class="waiting" alt="masked camera stream">
    <div id="nostream">no frame yet: waiting for the session&rsquo;s first masked frame</div>
  </div>
  <div id="right">
    <svg id="map" xmlns="http://www.w3.org/2000/svg" viewBox="0 0 500 500"
         role="img" aria-label="map of tags and people"></svg>
    <div id="legend">
      <span><i class="dot" style="background:#f5a524"></i>tag</span>
      <span><i class="dot" style="background:#34c77b"></i>person shown</span>
      <span><i class="dot" style="background:#6b7280"></i>person masked</span>
      <span><i class="dot" style="background:#8ab4f8;border-radius:0"></i>anchor</span>
      <span><i class="dot" style="background:#e879f9;border-radius:0;
        clip-path:polygon(50% 0,100% 100%,0 100%)"></i>camera</span>
    </div>
  </div>
</main>
<script>
(function () {
  "use strict";
  var NS = "http://www.w3.org/2000/svg";
  var W = 500, H = 500, MARGIN = 30;
  var body = document.body;
  var img = document.getElementById("stream");
  var left = document.getElementById("left");
  var map = document.getElementById("map");
  var statusLine = document.getElementById("status");
  var frames = 0, states = 0, n = 0;

  /* The stream: one /frame.jpg after another, each asked for once the last one loaded. */
  function nextFrame(delayMs) {
    setTimeout(function () { n += 1; img.src = "/frame.jpg?n=" + n; }, delayMs);
  }
  img.onload = function () {
    frames += 1;
    body.dataset.framesLoaded = String(frames);
    img.classList.remove("waiting");
    left.classList.remove("waiting");
    nextFrame(100);
  };
  img.onerror = function () { nextFrame(500); };

  function finite(v) { return typeof v === "number" && isFinite(v); }
  function xy(p) {
    return Array.isArray(p) && finite(p[0]) && finite(p[1]) ? [p[0], p[1]] : null;
  }
  function fmt(v, digits) { return finite(v) ? v.toFixed(digits) : "n/a"; }
  function el(name, attrs, text) {
    var e = document.createElementNS(NS, name);
    Object.keys(attrs).forEach(function (k) { e.setAttribute(k, String(attrs[k])); });
    if (text !== undefined) { e.textContent = text; }
    map.appendChild(e);
    return e;
  }

  /* The map's frame: metres to SVG pixels, equal scale on both axes, y up. */
  function fit(points) {
    var x0 = -1, x1 = 1, y0 = -1, y1 = 1;
    if (points.length) {
      x0 = Math.min.apply(null, points.map(function (p) { return p[0]; }));
      x1 = Math.max.apply(null, points.map(function (p) { return p[0]; }));
      y0 = Math.min.apply(null, points.map(function (p) { return p[1]; }));
      y1 = Math.max.apply(null, points.map(function (p) { return p[1]; }));
    }
    var span = Math.max(x1 - x0, y1 - y0, 2) * 1.1 + 1;
    var scale = (Math.min(W, H) - 2 * MARGIN) / span;
    var mx = (x0 + x1) / 2, my = (y0 + y1) / 2;
    return {
      scale: scale,
      px: function (x) { return W / 2 + (x - mx) * scale; },
      py: function (y) { return H / 2 - (y - my) * scale; },
      x0: mx - W / 2 / scale, x1: mx + W / 2 / scale,
      y0: my - H / 2 / scale, y1: my + H / 2 / scale
    };
  }

  function gridStep(f) {
    var steps = [0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000];
    for (var i = 0; i < steps.length; i++) {
      if ((f.x1 - f.x0) / steps[i] <= 10) { return steps[i]; }
    }
    return steps[steps.length - 1];
  }

  function drawGrid(f) {
    var step = gridStep(f), v, cls, digits = step < 1 ? 1 : 0;
    for (v = Math.ceil(f.x0 / step) * step; v <= f.x1; v += step) {
      cls = Math.abs(v) < step / 2 ? "axis" : "grid";
      el("line", {"class": cls, x1: f.px(v), x2: f.px(v), y1: 0, y2: H});
      el("text", {"class": "label", x: f.px(v) + 2, y: H - 4}, v.toFixed(digits));
    }
    for (v = Math.ceil(f.y0 / step) * step; v <= f.y1; v += step) {
      cls = Math.abs(v) < step / 2 ? "axis" : "grid";
      el("line", {"class": cls, x1: 0, x2: W, y1: f.py(v), y2: f.py(v)});
      el("text", {"class": "label", x: 2, y: f.py(v) - 2}, v.toFixed(digits));
    }
    el("text", {"class": "label", x: W - 4, y: 14, "text-anchor": "end"},
       "grid " + step + " m");
  }

  function drawMarks(f, anchor, camera) {
    if (anchor) {
      el("rect", {"class": "anchor", x: f.px(anchor[0]) - 6, y: f.py(anchor[1]) - 6,
                  width: 12, height: 12});
      el("text", {"class": "name", x: f.px(anchor[0]) + 9, y: f.py(anchor[1]) + 4}, "anchor");
    }
    if (camera) {
      var cx = f.px(camera[0]), cy = f.py(camera[1]);
      el("polygon", {"class": "camera",
                     points: [cx, cy - 8, cx - 7, cy + 6, cx + 7, cy + 6].join(" ")});
      el("text", {"class": "name", x: cx + 9, y: cy + 4}, "camera");
    }
  }

  function tagPositions(tags) {
    var where = {};
    tags.forEach(function (t) {
      var p = xy([t.x_m, t.y_m]);
      if (p) { where[String(t.tag_id)] = p; }
    });
    return where;
  }

  function drawTags(f, tags) {
    tags.forEach(function (t) {
      var p = xy([t.x_m, t.y_m]);
      if (!p) { return; }
      el("circle", {"class": "tag", "data-tag-id": String(t.tag_id),
                    cx: f.px(p[0]), cy: f.py(p[1]), r: 5});
      el("text", {"class": "name", x: f.px(p[0]) + 8, y: f.py(p[1]) - 6}, String(t.tag_id));
    });
  }

  function drawPeople(f, people, tagAt) {
    people.forEach(function (q) {
      var p = xy([q.x_m, q.y_m]);
      if (!p) { return; }
      var t = q.revealed ? tagAt[String(q.tag_id)] : null;
      if (t) {
        el("line", {"class": "link", x1: f.px(p[0]), y1: f.py(p[1]),
                    x2: f.px(t[0]), y2: f.py(t[1])});
      }
      el("circle", {"class": q.revealed ? "person revealed" : "person masked",
                    "data-track-id": String(q.track_id),
                    cx: f.px(p[0]), cy: f.py(p[1]), r: 8});
      el("text", {"class": "label", x: f.px(p[0]) + 9, y: f.py(p[1]) + 14},
         "#" + q.track_id);
    });
  }

  function statusText(s, tags, people) {
    var shown = people.filter(function (q) { return q.revealed; }).length;
    return "t " + fmt(s.t_s, 2) + " s | frame " + s.frame + " | " + fmt(s.fps, 1) +
      " fps | dropped " + s.dropped_frames + " | delay " + fmt(s.delay_s, 2) + " s | tags " +
      tags.length + " | people " + people.length + " (" + shown + " shown)";
  }

  function draw(s) {
    if (!s || typeof s !== "object" || Object.keys(s).length === 0) {
      statusLine.textContent = "waiting for the session\\u2026";
      return false;
    }
    var tags = Array.isArray(s.tags) ? s.tags : [];
    var people = Array.isArray(s.people) ? s.people : [];
    var anchor = xy(s.anchor_xy_m), camera = xy(s.camera_xy_m);
    var points = [anchor, camera].concat(
      tags.map(function (t) { return xy([t.x_m, t.y_m]); }),
      people.map(function (q) { return xy([q.x_m, q.y_m]); })
    ).filter(function (p) { return p !== null; });
    var f = fit(points);
    while (map.firstChild) { map.removeChild(map.firstChild); }
    drawGrid(f);
    drawMarks(f, anchor, camera);
    drawPeople(f, people, tagPositions(tags));
    drawTags(f, tags);
    statusLine.textContent = statusText(s, tags, people);
    return true;
  }

  /* The map: /state.json, drawn, then the next one 200 ms later. */
  function pollState() {
    fetch("/state.json?n=" + (states + 1), {cache: "no-store"})
      .then(function (r) {
        if (!r.ok) { throw new Error("HTTP " + r.status); }
        return r.json();
      })
      .then(function (s) {
        if (draw(s)) { states += 1; body.dataset.statesLoaded = String(states); }
      })
      .catch(function () { statusLine.textContent = "no connection to the live view"; })
      .then(function () { setTimeout(pollState, 200); });
  }

  nextFrame(0);
  pollState();
})();
</script>
</body>
</html>
"""
"""The page at ``/``: self-contained (no external resources), inline CSS and JS."""


def jsonable(obj: Any) -> Any:
    """``obj`` with only JSON types: NaN and infinities as ``None``, numpy values as Python.

    Args:
        obj: Dicts, lists, tuples, numpy arrays and scalars, numbers, strings, None; anything
            else becomes its ``str``.

    Returns:
        The same structure, made of dicts (string keys), lists, finite floats, ints, bools,
        strings and None.
    """
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return x if math.isfinite(x) else None
    return str(obj)


def state_json(state: dict) -> bytes:
    """The state as compact UTF-8 JSON, NaN written as ``null`` (see :func:`jsonable`)."""
    return json.dumps(jsonable(state), allow_nan=False, separators=(",", ":")).encode()


def encode_jpeg(frame_bgr: np.ndarray, quality: int) -> bytes:
    """One frame as JPEG bytes.

    Args:
        frame_bgr: (H, W, 3) BGR or (H, W) grey image; other dtypes than uint8 are clipped
            to 0..255.
        quality: JPEG quality, 0..100.

    Raises:
        ValueError: not an image, or OpenCV could not encode it.
    """
    a = np.asarray(frame_bgr)
    if a.ndim not in (2, 3) or a.size == 0 or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)):
        raise ValueError(f"not an image: shape {a.shape}")
    if a.dtype != np.uint8:
        a = np.clip(np.nan_to_num(a), 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", a, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"OpenCV could not encode a {a.shape} frame as JPEG")
    return buf.tobytes()


class _Server(ThreadingHTTPServer):
    """The HTTP server: daemon threads, one per connection; errors kept off stderr."""

    daemon_threads = True

    def __init__(self, address: tuple[str, int], view: LiveView) -> None:
        if ":" in address[0]:
            self.address_family = socket.AF_INET6
        self.view = view
        super().__init__(address, _Handler)

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A request's unexpected error goes to the debug log, not to stderr."""
        log.debug("live view: error serving %s", client_address, exc_info=True)


class _Handler(BaseHTTPRequestHandler):
    """The routes (see the module docstring)."""

    server: _Server
    timeout = _CLIENT_TIMEOUT_S
    server_version = "optincam-live"

    def log_message(self, format: str, *args: Any) -> None:
        """No per-request log lines on stderr."""

    def do_GET(self) -> None:
        """Serves one GET."""
        routes: dict[str, Callable[[], None]] = {
            "/": self._page, "/frame.jpg": self._frame,
            "/stream.mjpg": self._stream, "/state.json": self._state,
        }
        route = routes.get(urlsplit(self.path).path)
        try:
            if route is None:
                self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain; charset=utf-8")
            else:
                route()
        except OSError:  # the client went away or timed out, or stop() closed it
            self.close_connection = True

    def _send(self, status: HTTPStatus, body: bytes, content_type: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _page(self) -> None:
        self._send(HTTPStatus.OK, PAGE_HTML.encode(), "text/html; charset=utf-8")

    def _frame(self) -> None:
        jpeg = self.server.view.latest_jpeg()
        if jpeg is None:
            self._send(HTTPStatus.SERVICE_UNAVAILABLE, b"no frame yet\n",
                       "text/plain; charset=utf-8")
        else:
            self._send(HTTPStatus.OK, jpeg, "image/jpeg")

    def _state(self) -> None:
        self._send(HTTPStatus.OK, self.server.view.latest_state_json(), "application/json")

    def _stream(self) -> None:
        self.close_connection = True
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        for jpeg in self.server.view.new_frames(self.connection):
            head = (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                    f"Content-Length: {len(jpeg)}\r\n\r\n").encode()
            self.wfile.write(head + jpeg + b"\r\n")


class LiveView:
    """The masked stream and a map of tags and people, served to a browser.

    A stdlib :class:`~http.server.ThreadingHTTPServer` in a daemon thread; see the module
    docstring for the routes and the privacy rule (it serves only what :meth:`publish` was
    given). Usable as a context manager (start on enter, stop on exit).

    Args:
        host: The address to bind. The default, 127.0.0.1, serves this machine only;
            ``0.0.0.0`` exposes the stream to the network.
        port: The port; 0 picks any free one (see :attr:`url`).
        jpeg_quality: JPEG quality of the served frames, 0..100.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, jpeg_quality: int = 80) -> None:
        if not 0 <= int(jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be in 0..100, got {jpeg_quality}")
        self._host, self._port, self._quality = host, int(port), int(jpeg_quality)
        self._cond = threading.Condition()
        self._jpeg: bytes | None = None
        self._frame_seq = 0
        self._state = b"{}"
        self._streams: set[socket.socket] = set()
        self._started = self._stopped = False
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Binds the address and serves in a daemon thread. A second call does nothing.

        Raises:
            RuntimeError: after :meth:`stop` (a stopped view does not start again).
            OSError: the address could not be bound.
        """
        if self._stopped:
            raise RuntimeError("LiveView was stopped; make a new one")
        if self._started:
            return
        self._server = _Server((self._host, self._port), self)
        self._thread = threading.Thread(target=self._server.serve_forever,
                                        kwargs={"poll_interval": _POLL_S},
                                        name="optincam-live-view", daemon=True)
        self._thread.start()
        self._started = True

    def stop(self) -> None:
        """Stops serving, promptly: open MJPEG streams end, the port is released. Idempotent."""
        with self._cond:
            if self._stopped:
                return
            self._stopped = True
            self._cond.notify_all()
            streams = list(self._streams)
        for conn in streams:  # unblocks a stream stuck writing to a client that reads nothing
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
        if self._thread is not None:
            self._thread.join(timeout=1.0)

    def __enter__(self) -> LiveView:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    @property
    def url(self) -> str:
        """``http://HOST:PORT/`` with the bound port.

        Raises:
            RuntimeError: before :meth:`start`.
        """
        if self._server is None:
            raise RuntimeError("LiveView is not started")
        port = self._server.server_address[1]
        host = f"[{self._host}]" if ":" in self._host else self._host
        return f"http://{host}:{port}/"

    def publish(self, frame_bgr: np.ndarray | None, state: dict) -> None:
        """Makes this the latest frame and state; thread-safe.

        The frame is encoded as JPEG here, once, whatever the number of clients.

        Args:
            frame_bgr: The emitted frame, already masked (BGR, or grey); None keeps the last
                frame and updates only the state.
            state: JSON-able dict (see the module docstring); NaN is served as ``null``.

        Raises:
            ValueError: ``frame_bgr`` is not an image OpenCV can encode.
        """
        jpeg = None if frame_bgr is None else encode_jpeg(frame_bgr, self._quality)
        body = state_json(state)
        with self._cond:
            if jpeg is not None:
                self._jpeg = jpeg
                self._frame_seq += 1
            self._state = body
            self._cond.notify_all()

    def latest_jpeg(self) -> bytes | None:
        """The latest published frame as JPEG, None before the first."""
        with self._cond:
            return self._jpeg

    def latest_state_json(self) -> bytes:
        """The latest published state as JSON, ``{}`` before the first."""
        with self._cond:
            return self._state

    def new_frames(self, conn: socket.socket | None = None) -> Iterator[bytes]:
        """Each newly published frame's JPEG once (the latest, if several came), until stop().

        Args:
            conn: The client's socket, closed by :meth:`stop` if it is still open then.
        """
        seen = 0
        with self._cond:
            if self._stopped:
                return
            if conn is not None:
                self._streams.add(conn)
        try:
            while True:
                with self._cond:
                    if not self._stopped and self._frame_seq == seen:
                        self._cond.wait(timeout=_STREAM_WAIT_S)
                    if self._stopped:
                        return
                    if self._frame_seq == seen or self._jpeg is None:
                        continue
                    seen, jpeg = self._frame_seq, self._jpeg
                yield jpeg
        finally:
            if conn is not None:
                with self._cond:
                    self._streams.discard(conn)
