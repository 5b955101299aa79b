"""Fault injection (issue 27): does ``optincam run`` fail closed?

A simulated recording (``optincam simulate``, 12 people, 2 tags, 30 s, with video) is run
once clean, then once per fault, each on a copy of the recording with one fault injected:

* ``uwb_gap``: the UWB stream stops for 8 s and resumes;
* ``clock_jump``: one tag's clock jumps 3 s ahead halfway;
* ``duplicated`` / ``reordered``: a fifth of the readings twice / the rows shuffled;
* ``nan_inf``: 5 % of the ranges and azimuths NaN or inf;
* ``video_truncated`` / ``video_corrupt``: the video cut at half its bytes / 64 KiB of
  its middle overwritten with noise;
* ``sigterm`` / ``sigint``: the run's process signalled mid-run (0.5 s after its staging
  folder appears);
* ``disk_full``: the run's files limited to 256 KiB each (``RLIMIT_FSIZE``: a write
  beyond fails as on a full disk).

For each: the outcome (``ok``: exit 0; ``error``: exit 2 with a message naming the
problem; ``signal``; ``crash``: a traceback or another exit), whether anything
half-written is left (a staging folder ``.optincam-run-*``, or a run output of the clean
run left beside a failed run's), and the **unmatched reveals**: revealed rows that the
ground truth does not confirm (the box is not the tag's carrier at IoU 0.5) and that the
clean run does not have (the fault's own, beyond the matcher's baseline). Ends with
``unmatched_reveals_under_faults: N`` (the total), ``faults_failing: F`` and
``half_written_outputs: H``.

    .venv/bin/python benchmarks/faults.py [--keep DIR] [--only uwb_gap,...]
"""

from __future__ import annotations

import argparse
import csv
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from optincam.geometry.boxes import box_iou
from optincam.io.tables import GroundTruth, Identities

#: The installed command line, beside the interpreter running this benchmark.
OPTINCAM = str(Path(sys.executable).parent / "optincam")
RUN_OUTPUTS = ("tag_tracks.csv", "tracklets.csv", "identities.csv", "masked.mp4",
               "masked_frames.csv", "run.json")


def _rows(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as f:
        r = list(csv.reader(f))
    return r[0], r[1:]


def _write(path: Path, header: list[str], rows: list[list[str]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def fault_uwb(rec: Path, kind: str, rng: np.random.Generator) -> None:
    header, rows = _rows(rec / "uwb.csv")
    ti, gi = header.index("t_s"), header.index("tag_id")
    t = np.array([float(r[ti]) for r in rows])
    t0, t1 = np.quantile(t, 0.4), np.quantile(t, 0.4) + 8.0
    if kind == "uwb_gap":
        rows = [r for r, tt in zip(rows, t, strict=True) if not t0 <= tt < t1]
    elif kind == "clock_jump":
        tag = sorted({r[gi] for r in rows})[0]
        for r, tt in zip(rows, t, strict=True):
            if r[gi] == tag and tt >= np.median(t):
                r[ti] = f"{tt + 3.0:.6f}"
    elif kind == "duplicated":
        dup = rng.random(len(rows)) < 0.2
        rows = [x for r, d in zip(rows, dup, strict=True) for x in ([r, list(r)] if d else [r])]
    elif kind == "reordered":
        rows = [rows[i] for i in rng.permutation(len(rows))]
    elif kind == "nan_inf":
        for name in ("range_m", "azimuth_deg"):
            k = header.index(name)
            for r in rows:
                if r[k] and rng.random() < 0.05:
                    r[k] = str(rng.choice(["nan", "inf", "-inf"]))
    _write(rec / "uwb.csv", header, rows)


def fault_video(rec: Path, kind: str, rng: np.random.Generator) -> None:
    v = rec / "video.mp4"
    data = bytearray(v.read_bytes())
    if kind == "video_truncated":
        data = data[:len(data) // 2]
    else:
        mid = len(data) // 2
        data[mid:mid + 65536] = rng.integers(0, 256, 65536, dtype=np.uint8).tobytes()
    v.write_bytes(bytes(data))


def run(rec: Path, out: Path, kind: str) -> tuple[str, str]:
    """Run ``optincam run`` on ``rec`` into ``out``; the outcome and the last stderr line."""
    cmd = [OPTINCAM, "run", str(rec), "--calibration",
           str(rec / "calibration_true.json"), "--out", str(out), "--quiet"]
    def limit() -> None:
        # SIGINT as a terminal delivers it (a background job of a non-interactive shell
        # inherits it ignored, and Python keeps ignoring it)
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        if kind == "disk_full":
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a kill
            resource.setrlimit(resource.RLIMIT_FSIZE, (256 * 1024, 256 * 1024))
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=limit)
    if kind in ("sigterm", "sigint"):  # mid-run: once its staging folder exists
        t0 = time.monotonic()
        while p.poll() is None and not list(out.glob(".optincam-run-*")) and \
                time.monotonic() - t0 < 120:
            time.sleep(0.05)
        time.sleep(0.5)
        p.send_signal(signal.SIGTERM if kind == "sigterm" else signal.SIGINT)
    _, err = p.communicate(timeout=600)
    last = (err.strip().splitlines() or [""])[-1][:140]
    if p.returncode == 0:
        return "ok", last
    if p.returncode == 2 and "Traceback" not in err:
        return "error", last
    if p.returncode < 0 or p.returncode in (130, 143, -15, -2):
        return "signal", last
    return "crash", last


def wrong_reveals(out: Path, gt: GroundTruth) -> set[tuple[int, int]]:
    """(frame, track) of revealed rows whose box is not their tag's carrier."""
    ids = Identities.from_csv(out / "identities.csv")
    bad = set()
    rev = np.flatnonzero(ids.revealed)
    for f in np.unique(ids.frame[rev]):
        rows = rev[ids.frame[rev] == f]
        sel = gt.frame == f
        for r in rows:
            ok = False
            if sel.any():
                iou = box_iou(ids.xyxy[r][None], gt.xyxy[sel])[0]
                k = int(np.argmax(iou))
                ok = iou[k] >= 0.5 and gt.tag_id[sel][k] == ids.tag_id[r]
            if not ok:
                bad.add((int(f), int(ids.track_id[r])))
    return bad


def half_written(out: Path, outcome: str) -> list[str]:
    """What a run left that it should not have."""
    left = [p.name for p in out.glob(".optincam-run-*")] if out.exists() else []
    if outcome != "ok" and out.exists():
        left += [n for n in RUN_OUTPUTS if (out / n).exists()]
    return left


FAULTS = ("uwb_gap", "clock_jump", "duplicated", "reordered", "nan_inf", "video_truncated",
          "video_corrupt", "sigterm", "sigint", "disk_full")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--keep", help="keep the recordings and runs in this folder")
    ap.add_argument("--only", help="comma-separated faults (default: all)")
    args = ap.parse_args()
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="optincam_faults_"))
    root.mkdir(parents=True, exist_ok=True)
    faults = args.only.split(",") if args.only else FAULTS
    rng = np.random.default_rng(0)
    try:
        base = root / "rec"
        if not (base / "uwb.csv").exists():
            subprocess.run([OPTINCAM, "simulate", "--out", str(base),
                            "--people", "12", "--tags", "2", "--seconds", "30", "--seed", "5"],
                           check=True, stdout=subprocess.DEVNULL)
        gt = GroundTruth.from_csv(base / "gt.csv")
        clean_out = root / "clean"
        outcome, msg = run(base, clean_out, "clean")
        assert outcome == "ok", f"the clean run failed: {msg}"
        clean = wrong_reveals(clean_out, gt)
        total = failing = left_total = 0
        print(f"{'fault':<16} {'outcome':<8} {'new wrong reveals':>18} {'half-written':<14} "
              f"message")
        for kind in faults:
            rec = root / f"rec_{kind}"
            if rec.exists():
                shutil.rmtree(rec)
            shutil.copytree(base, rec, symlinks=True)
            if kind in ("uwb_gap", "clock_jump", "duplicated", "reordered", "nan_inf"):
                fault_uwb(rec, kind, rng)
            elif kind.startswith("video_"):
                fault_video(rec, kind, rng)
            out = root / f"out_{kind}"
            if out.exists():
                shutil.rmtree(out)
            outcome, msg = run(rec, out, kind)
            new = len(wrong_reveals(out, gt) - clean) if outcome == "ok" else 0
            left = half_written(out, outcome)
            total += new
            left_total += len(left)
            failing += int(outcome == "crash" or new > 0 or bool(left))
            print(f"{kind:<16} {outcome:<8} {new:>18d} {','.join(left) or '-':<14} {msg}")
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    print(f"clean_wrong_reveals: {len(clean)}")
    print(f"unmatched_reveals_under_faults: {total}")
    print(f"half_written_outputs: {left_total}")
    print(f"faults_failing: {failing}")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
