"""A JSON-lines stream of the identities, for other services (``optincam run --events``).

One JSON object per identity row, in frame order (then track id), one line each::

    {"frame": 12, "t_s": 1.2, "track_id": 3, "revealed": true, "tag_id": "A",
     "confidence": 0.998, "xyxy": [412.0, 80.5, 470.2, 260.0]}

``tag_id`` is null for a masked row; ``confidence`` is the row's carrier posterior of its
likeliest tag (``identities.csv``'s ``confidence``), null where not finite. To a file the
stream is written atomically (a reader never sees half of it); to standard output it is
written and flushed line by line.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

import numpy as np

from optincam.io.tables import Identities

__all__ = ["identity_events", "write_events"]


def identity_events(identities: Identities) -> Iterator[dict]:
    """The event of every identity row, in frame then track order."""
    order = np.lexsort((identities.track_id, identities.frame))
    for i in order.tolist():
        conf = float(identities.confidence[i])
        tag = str(identities.tag_id[i])
        yield {"frame": int(identities.frame[i]), "t_s": float(identities.t_s[i]),
               "track_id": int(identities.track_id[i]), "revealed": bool(tag),
               "tag_id": tag or None, "confidence": conf if math.isfinite(conf) else None,
               "xyxy": [float(v) for v in identities.xyxy[i]]}


def _write(events: Iterator[dict], f: TextIO, flush: bool) -> int:
    n = 0
    for ev in events:
        f.write(json.dumps(ev, allow_nan=False) + "\n")
        if flush:
            f.flush()
        n += 1
    return n


def write_events(identities: Identities, target: str | Path) -> int:
    """Write the stream to ``target`` (a path, or ``-`` for standard output).

    Returns:
        The number of events written.
    """
    if str(target) == "-":
        return _write(identity_events(identities), sys.stdout, flush=True)
    path = Path(target)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            n = _write(identity_events(identities), f, flush=False)
        tmp.replace(path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return n
