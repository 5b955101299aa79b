"""``optincam live``: cameras and UWB devices in, masked video out, in real time.

Capture threads stamp frames (:mod:`optincam.live.frames`) and UWB readings
(:mod:`optincam.live.uwb_source`) on arrival; :class:`optincam.live.session.LiveSession`
runs the online pipeline on them and emits each frame's decision once, ``delay_s`` after
it; :mod:`optincam.live.segments` writes the masked video in segments (a crash loses at
most the current one); :mod:`optincam.live.view` serves the masked stream and a map of
tags and people to a browser.
"""
