"""Throughput of ``optincam batch``: recordings per minute, and its overhead over ``run``.

``--recordings`` small recordings are simulated (``optincam simulate --out D --people 4
--seconds 6 --no-video``, seeds 1..N) and run with their true calibration, offline,
without video, each measurement into fresh output folders:

* ``run`` in-process: ``run_recording`` on each recording in turn (the baseline, after
  one untimed run that pays the imports and first calls);
* ``optincam run`` as one process per recording (a shell loop), and ``optincam batch
  --no-ray`` as one process for them all (interpreter start and imports included);
* ``run_batch`` in-process, sequential: its overhead over the baseline is the manifest,
  the resumption check (hashing the inputs), the summary;
* the resumption pass: the same batch again, every row skipped;
* with Ray installed: ``run_batch`` as Ray tasks on a local Ray with 1 and 2 CPUs, the
  Ray start (``ray.init``) timed apart from the batch (a batch that starts its own Ray
  pays both). Without Ray these lines are left out and the output says so.

Usage::

    .venv/bin/python benchmarks/batch.py [--recordings 8] [--seconds 6] [--repeat 3]

Ends with ``name: value`` lines (``*_per_min``: recordings per minute).
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from optincam.batch import ray_available, run_batch
from optincam.pipeline import run_recording
from optincam.sim.cli import main as simulate_main

BIN = Path(sys.executable).parent


def write_manifest(path: Path, recs: list[Path], out_root: str) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["recording", "calibration", "out"])
        for r in recs:
            w.writerow([str(r), str(r / "calibration_true.json"), f"{out_root}/{r.name}"])
    return path


def optincam_cmd() -> list[str]:
    exe = BIN / "optincam"
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "optincam.cli.main"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--recordings", type=int, default=8, help="recordings (default 8)")
    p.add_argument("--seconds", type=float, default=6.0,
                   help="length of each recording (default 6)")
    p.add_argument("--repeat", type=int, default=3,
                   help="in-process baseline and sequential batch: runs of each, fastest "
                        "kept (default 3)")
    args = p.parse_args(argv)
    n = args.recordings
    figures: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="optincam_batch_bench_") as tmp:
        work = Path(tmp)
        recs = []
        for i in range(1, n + 1):
            rec = work / f"rec{i:02d}"
            with open(os.devnull, "w") as null:
                stdout, sys.stdout = sys.stdout, null
                try:
                    assert simulate_main(["--out", str(rec), "--people", "4", "--seconds",
                                          f"{args.seconds:g}", "--seed", str(i),
                                          "--no-video"]) == 0
                finally:
                    sys.stdout = stdout
            recs.append(rec)
        print(f"{n} recordings of 4 people, {args.seconds:g} s each; {os.cpu_count()} CPUs")

        # one run first, untimed: the imports and first-call costs are not the batch's
        run_recording(recs[0], recs[0] / "calibration_true.json", work / "warm",
                      write_video=False)
        # the baseline and the sequential batch in turn, --repeat times, fastest kept
        t_plain = t_seq = float("inf")
        for k in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            for r in recs:
                run_recording(r, r / "calibration_true.json", work / f"plain{k}" / r.name,
                              write_video=False)
            t_plain = min(t_plain, time.perf_counter() - t0)
            m = write_manifest(work / f"seq{k}.csv", recs, f"seq{k}")
            res = run_batch(m, use_ray=False, write_video=False, say=None)
            assert res.exit_code == 0, [r.error for r in res.failed]
            t_seq = min(t_seq, res.seconds)
        figures["run_inprocess_per_min"] = 60 * n / t_plain
        figures["batch_sequential_per_min"] = 60 * n / t_seq
        figures["batch_sequential_overhead_s_per_recording"] = (t_seq - t_plain) / n
        figures["batch_sequential_overhead_percent"] = 100 * (t_seq / t_plain - 1)
        again = run_batch(m, use_ray=False, write_video=False, say=None)
        assert again.counts["skipped"] == n
        figures["batch_resume_check_ms_per_recording"] = 1000 * again.seconds / n

        t0 = time.perf_counter()
        for r in recs:
            subprocess.run([*optincam_cmd(), "run", str(r), "--calibration",
                            str(r / "calibration_true.json"), "--out",
                            str(work / "cli_run" / r.name), "--no-video", "--quiet"],
                           check=True, capture_output=True)
        t_cli_run = time.perf_counter() - t0
        figures["run_cli_loop_per_min"] = 60 * n / t_cli_run

        m = write_manifest(work / "cli_batch.csv", recs, "cli_batch")
        t0 = time.perf_counter()
        subprocess.run([*optincam_cmd(), "batch", str(m), "--no-ray", "--no-video",
                        "--quiet"], check=True, capture_output=True)
        t_cli_batch = time.perf_counter() - t0
        figures["batch_cli_sequential_per_min"] = 60 * n / t_cli_batch

        print(f"run in-process {t_plain:.2f} s; optincam run x{n} {t_cli_run:.2f} s; "
              f"optincam batch --no-ray {t_cli_batch:.2f} s; run_batch sequential "
              f"{t_seq:.2f} s; all skipped {again.seconds:.2f} s")

        if ray_available():
            import ray

            for workers in (1, 2):
                t0 = time.perf_counter()
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
                t_init = time.perf_counter() - t0
                try:
                    m = write_manifest(work / f"ray{workers}.csv", recs, f"ray{workers}")
                    res = run_batch(m, workers=workers, use_ray=True, write_video=False,
                                    say=None)
                    assert res.exit_code == 0, [r.error for r in res.failed]
                finally:
                    ray.shutdown()
                figures[f"batch_ray_{workers}_workers_per_min"] = 60 * n / res.seconds
                figures[f"batch_ray_{workers}_workers_with_start_per_min"] = \
                    60 * n / (res.seconds + t_init)
                figures[f"ray_init_{workers}_cpus_s"] = t_init
                print(f"ray, {workers} worker(s): start {t_init:.2f} s, batch "
                      f"{res.seconds:.2f} s")
        else:
            print("ray not installed (pip install 'optincam[ray]'): sequential only, no "
                  "Ray figures")
    for k, v in figures.items():
        print(f"{k}: {v:.3f}" if not k.endswith("per_min") else f"{k}: {v:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
