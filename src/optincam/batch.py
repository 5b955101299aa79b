"""``optincam batch``: run many recordings from a manifest, one after another or as Ray
tasks, resuming where an earlier batch stopped.

The manifest is a CSV file (header ``recording,calibration,out`` and optionally ``walk``,
``gt``, ``online``, ``delay``) or JSON lines (one object a line with the same keys).
Relative paths are resolved against the manifest's folder. Per row:

* ``walk`` given and ``calibration`` missing: ``optincam calibrate WALK --out
  CALIBRATION`` first (once per calibration file, however many rows use it);
* ``optincam run RECORDING --calibration CALIBRATION --out OUT [--online [--delay D]]``,
  skipped when ``OUT/run.json`` is of a finished run on the same inputs (its
  ``inputs_sha256`` equal to the current files' hashes) in the same mode and delay;
* ``gt`` given: ``optincam evaluate OUT --gt GT`` after the run (also after a skipped run
  whose ``evaluation.json`` is missing).

A failed row is reported and the others go on. The summary (one row per manifest row) is
written atomically to ``batch_summary.csv`` beside the manifest.

With Ray (``pip install optincam[ray]``) the rows are Ray tasks, one CPU each: on a local
Ray started with ``num_cpus=workers`` or on a cluster (``ray_address``; its workers must
see the manifest's paths, e.g. on a shared file system, and have optincam installed).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from optincam.io.errors import InputFileError

__all__ = ["BatchResult", "BatchRow", "RowResult", "SUMMARY_NAME", "current_inputs",
           "format_summary", "is_done", "ray_available", "read_manifest", "run_batch"]

#: The summary file written beside the manifest.
SUMMARY_NAME = "batch_summary.csv"
REQUIRED = ("recording", "calibration", "out")
OPTIONAL = ("walk", "gt", "online", "delay")
KEYS = REQUIRED + OPTIONAL
SUMMARY_COLUMNS = ("row", "line", "recording", "out", "status", "seconds",
                   "revealed_tracklets", "fps", "recall", "error")
_TRUE = {"1", "true", "yes", "y", "on"}
_FALSE = {"", "0", "false", "no", "n", "off"}


@dataclass(frozen=True)
class BatchRow:
    """One manifest row, its paths absolute.

    Attributes:
        row: 1-based row number (data rows only).
        line: The manifest line it was read from (1-based; a CSV header is line 1).
        recording: The recording folder.
        calibration: The ``calibration.json`` to run with.
        out: The output folder.
        walk: A calibration walk to calibrate into ``calibration`` when it is missing.
        gt: A ``gt.csv`` to evaluate the run against.
        online: Decide each frame causally.
        delay: Online output delay in seconds (None: the configuration's default).
    """

    row: int
    line: int
    recording: Path
    calibration: Path
    out: Path
    walk: Path | None = None
    gt: Path | None = None
    online: bool = False
    delay: float | None = None

    def config(self):  # noqa: ANN201
        """The run configuration of this row: None (the default) without a delay, else the
        default one with its delay."""
        if self.delay is None:
            return None
        from optincam.config import RunConfig

        config = RunConfig()
        return replace(config, online=replace(config.online, delay_s=self.delay))


@dataclass
class RowResult:
    """What became of one row.

    Attributes:
        row, line, recording, out: As in :class:`BatchRow`.
        status: ``ok`` (run now), ``skipped`` (done before, same inputs) or ``failed``.
        seconds: Wall time of the row (run, evaluation; the check alone when skipped).
        revealed_tracklets: ``run.json``'s ``counts.revealed_tracklets`` (None: failed).
        fps: ``run.json``'s ``fps_total`` (of the run that made the outputs).
        recall: ``evaluation.json``'s identification recall where ``gt`` was given.
        error: The error message of a failed row (one line), else empty.
    """

    row: int
    line: int
    recording: str
    out: str
    status: str
    seconds: float = 0.0
    revealed_tracklets: int | None = None
    fps: float | None = None
    recall: float | None = None
    error: str = ""

    def as_csv_row(self) -> list[str]:
        """The row of ``batch_summary.csv``."""
        def fmt(v: Any) -> str:
            return "" if v is None else str(v)
        return [str(self.row), str(self.line), self.recording, self.out, self.status,
                f"{self.seconds:.3f}", fmt(self.revealed_tracklets), fmt(self.fps),
                "" if self.recall is None else f"{self.recall:.4f}", self.error]


@dataclass
class BatchResult:
    """A batch's rows and where its summary went.

    Attributes:
        rows: One result per manifest row, in manifest order.
        summary_path: ``batch_summary.csv``.
        executor: ``sequential``, ``ray (local, N CPUs)`` or ``ray (ADDRESS)``.
        seconds: Wall time of the whole batch (Ray's start included).
    """

    rows: list[RowResult]
    summary_path: Path
    executor: str
    seconds: float
    counts: dict[str, int] = field(default_factory=dict)

    @property
    def failed(self) -> list[RowResult]:
        """The failed rows."""
        return [r for r in self.rows if r.status == "failed"]

    @property
    def exit_code(self) -> int:
        """0 when every row succeeded (run or skipped), 1 when any failed."""
        return 1 if self.failed else 0


# ------------------------------------------------------------------------------ manifest

def read_manifest(path: str | Path) -> list[BatchRow]:
    """Read and check a manifest (CSV, or JSON lines: ``.jsonl``/``.ndjson`` or a first
    non-blank character ``{``). Blank lines and lines starting with ``#`` are skipped.

    Raises:
        InputFileError: Naming the manifest, the line and the problem: unreadable file, a
            missing or unknown column/key, an empty required value, a bad ``online`` or
            ``delay``, two rows writing into one ``out``, one calibration made from two
            different walks, no rows at all.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "manifest not found")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise InputFileError(path, f"cannot read manifest: {e}") from None
    first = next((ln.strip() for ln in text.splitlines()
                  if ln.strip() and not ln.lstrip().startswith("#")), "")
    jsonl = path.suffix.lower() in (".jsonl", ".ndjson") or first.startswith("{")
    raw = _jsonl_records(path, text) if jsonl else _csv_records(path, text)
    base = path.resolve().parent
    rows: list[BatchRow] = []
    for line, rec in raw:
        rows.append(_row(path, base, len(rows) + 1, line, rec))
    if not rows:
        raise InputFileError(path, "manifest has no rows")
    _check_rows(path, rows)
    return rows


def _csv_records(path: Path, text: str) -> Iterator[tuple[int, dict[str, str]]]:
    lines = [(i, ln) for i, ln in enumerate(text.splitlines(), 1)
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputFileError(path, "manifest is empty (a header recording,calibration,out "
                                   "is required)")
    header_line, header_text = lines[0]
    header = [h.strip().lower() for h in next(csv.reader([header_text]))]
    for name in header:
        if name not in KEYS:
            raise InputFileError(path, f"unknown column {name!r} (known: {', '.join(KEYS)})",
                                 header_line)
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise InputFileError(path, f"column {dup[0]!r} appears twice", header_line)
    missing = [k for k in REQUIRED if k not in header]
    if missing:
        raise InputFileError(path, f"header lacks column{'s' if len(missing) > 1 else ''} "
                                   f"{', '.join(missing)} (required: {', '.join(REQUIRED)})",
                             header_line)
    for i, ln in lines[1:]:
        try:
            values = next(csv.reader(io.StringIO(ln)))
        except csv.Error as e:
            raise InputFileError(path, f"bad CSV: {e}", i) from None
        if len(values) != len(header):
            raise InputFileError(path, f"{len(values)} fields, the header has {len(header)}",
                                 i)
        yield i, {h: v.strip() for h, v in zip(header, values, strict=True)}


def _jsonl_records(path: Path, text: str) -> Iterator[tuple[int, dict[str, Any]]]:
    for i, ln in enumerate(text.splitlines(), 1):
        if not ln.strip() or ln.lstrip().startswith("#"):
            continue
        try:
            rec = json.loads(ln)
        except json.JSONDecodeError as e:
            raise InputFileError(path, f"invalid JSON: {e.msg} (column {e.colno})", i) \
                from None
        if not isinstance(rec, dict):
            raise InputFileError(path, f"expected a JSON object, got {type(rec).__name__}",
                                 i)
        unknown = sorted(set(rec) - set(KEYS))
        if unknown:
            raise InputFileError(path, f"unknown key {unknown[0]!r} (known: "
                                       f"{', '.join(KEYS)})", i)
        yield i, rec


def _row(path: Path, base: Path, row: int, line: int, rec: dict[str, Any]) -> BatchRow:
    def where(problem: str) -> InputFileError:
        return InputFileError(path, problem, line)

    def get_path(key: str, required: bool) -> Path | None:
        v = rec.get(key)
        if v is None or (isinstance(v, str) and not v.strip()):
            if required:
                raise where(f"{key!r} is empty (required)")
            return None
        if not isinstance(v, str):
            raise where(f"{key!r} must be a path (a string), got {v!r}")
        p = Path(v.strip()).expanduser()
        return p if p.is_absolute() else base / p

    recording, calibration, out = (get_path(k, True) for k in REQUIRED)
    online = _parse_bool(rec.get("online"))
    if online is None:
        raise where(f"'online' must be true or false, got {rec.get('online')!r}")
    delay = _parse_delay(rec.get("delay"))
    if delay is False:
        raise where(f"'delay' must be a number of seconds >= 0, got {rec.get('delay')!r}")
    if delay is not None and not online:
        raise where("'delay' applies to online rows (set online to true): offline runs "
                    "decide from the whole recording")
    r = BatchRow(row=row, line=line, recording=recording, calibration=calibration, out=out,
                 walk=get_path("walk", False), gt=get_path("gt", False), online=online,
                 delay=delay)
    try:
        r.config()
    except ValueError as e:
        raise where(f"'delay': {e}") from None
    return r


def _parse_bool(v: Any) -> bool | None:
    if v is None or isinstance(v, bool):
        return bool(v)
    if isinstance(v, int) and v in (0, 1):
        return bool(v)
    if isinstance(v, str):
        s = v.strip().lower()
        if s in _TRUE:
            return True
        if s in _FALSE:
            return False
    return None


def _parse_delay(v: Any) -> float | None | bool:
    """The delay, None (not given) or False (bad)."""
    if v is None or (isinstance(v, str) and not v.strip()):
        return None
    if isinstance(v, bool):
        return False
    try:
        d = float(v)
    except (TypeError, ValueError):
        return False
    return d if math.isfinite(d) and d >= 0 else False


def _check_rows(path: Path, rows: list[BatchRow]) -> None:
    outs: dict[Path, BatchRow] = {}
    walks: dict[Path, BatchRow] = {}
    for r in rows:
        key = Path(os.path.normpath(r.out))
        if key in outs:
            raise InputFileError(path, f"'out' {r.out} is also line {outs[key].line}'s: two "
                                       "rows would overwrite each other's outputs", r.line)
        outs[key] = r
        if r.walk is not None:
            cal = Path(os.path.normpath(r.calibration))
            other = walks.get(cal)
            if other is not None and os.path.normpath(other.walk) != os.path.normpath(r.walk):
                raise InputFileError(path, f"calibration {r.calibration} is made from walk "
                                           f"{other.walk} on line {other.line} and from "
                                           f"{r.walk} here", r.line)
            walks.setdefault(cal, r)


# ---------------------------------------------------------------------------- resumption

def current_inputs(row: BatchRow) -> dict[str, str] | None:
    """The ``inputs_sha256`` a run of ``row`` would record now (as
    :func:`optincam.pipeline.run_recording` does: the recording's files, the calibration
    and its NLoS model), or None where a file is missing or the calibration unreadable."""
    from optincam.io.calibration import Calibration
    from optincam.io.recording import file_sha256, find_video

    rec = row.recording
    files = [rec / n for n in ("uwb.csv", "frames.csv", "camera.json")]
    video = find_video(rec) if rec.is_dir() else None
    if video is not None:
        files.append(video)
    if (rec / "detections.csv").is_file():
        files.append(rec / "detections.csv")
    if not row.calibration.is_file():
        return None
    files.append(row.calibration)
    try:
        calib = Calibration.from_json(row.calibration)
    except (ValueError, OSError):
        return None
    if calib.nlos_model is not None and Path(calib.nlos_model).is_file():
        files.append(Path(calib.nlos_model))
    try:
        return {p.name: file_sha256(p) for p in files}
    except OSError:
        return None


def is_done(row: BatchRow) -> dict | None:
    """The ``run.json`` of a finished run of ``row`` on the current inputs (same hashes,
    same mode and online delay), or None when the row must be run."""
    try:
        summary = json.loads((row.out / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(summary, dict):
        return None
    if summary.get("mode") != ("online" if row.online else "offline"):
        return None
    if row.online:
        try:
            delay = float(summary["config"]["online"]["delay_s"])
        except (KeyError, TypeError, ValueError):
            return None
        config = row.config()
        if config is None:
            from optincam.config import RunConfig

            config = RunConfig()
        if delay != float(config.online.delay_s):
            return None
    now = current_inputs(row)
    if now is None or summary.get("inputs_sha256") != now:
        return None
    return summary


# --------------------------------------------------------------------------------- tasks

def process_row(row: BatchRow, write_video: bool = True) -> RowResult:
    """Run (or skip) one row, then evaluate it; every error becomes a failed result."""
    t0 = time.perf_counter()
    res = RowResult(row.row, row.line, str(row.recording), str(row.out), "failed")
    try:
        summary = is_done(row)
        if summary is not None:
            res.status = "skipped"
        else:
            from optincam.pipeline import run_recording

            result = run_recording(row.recording, row.calibration, row.out,
                                   online=row.online, config=row.config(),
                                   write_video=write_video)
            summary = result.summary
            res.status = "ok"
        res.revealed_tracklets = summary.get("counts", {}).get("revealed_tracklets")
        res.fps = summary.get("fps_total")
        if row.gt is not None:
            res.recall = _evaluate(row, fresh=res.status == "ok")
    except Exception as e:  # noqa: BLE001 - a failed row is reported, the others go on
        res.status = "failed"
        res.error = _message(e)
    res.seconds = round(time.perf_counter() - t0, 3)
    return res


def _evaluate(row: BatchRow, fresh: bool) -> float | None:
    """Evaluate the row's run against its ``gt`` (a skipped run only where its
    ``evaluation.json`` is missing); the recall."""
    ev = row.out / "evaluation.json"
    if not fresh and ev.is_file():
        try:
            return float(json.loads(ev.read_text(encoding="utf-8"))
                         ["identification"]["recall"])
        except (OSError, ValueError, KeyError, TypeError):
            pass
    from optincam.evaluation.metrics import evaluate_run
    from optincam.evaluation.report import write_evaluation

    result = evaluate_run(row.out, row.gt)
    write_evaluation(result, row.out)
    return float(result["identification"]["recall"])


def calibrate_task(walk: Path, calibration: Path) -> tuple[float, str]:
    """Calibrate ``walk`` into ``calibration`` (skipped if it exists by now); (seconds,
    error message or empty)."""
    t0 = time.perf_counter()
    try:
        if not calibration.is_file():
            from optincam.calibration.calibrate import calibrate_recording

            calibrate_recording(walk, calibration)
        err = ""
    except Exception as e:  # noqa: BLE001
        err = _message(e)
    return round(time.perf_counter() - t0, 3), err


def _message(e: BaseException) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    if isinstance(e, (ValueError, FileNotFoundError)):  # InputFileError among them
        return text
    return f"{type(e).__name__}: {text}"


# ----------------------------------------------------------------------------- executors

def ray_available() -> bool:
    """Whether ``ray`` can be imported."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


class _Sequential:
    name = "sequential"

    def map(self, fn: Callable, args: list[tuple]) -> Iterator[tuple[int, Any, str]]:
        for i, a in enumerate(args):
            yield i, fn(*a), ""

    def close(self) -> None:
        pass


class _Ray:
    def __init__(self, address: str | None, workers: int | None) -> None:
        import ray

        self.ray = ray
        self.owned = not ray.is_initialized()
        local = address in (None, "", "local")
        if self.owned:
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
            if local:
                kwargs["num_cpus"] = workers or os.cpu_count() or 1
            else:
                kwargs["address"] = address
            ray.init(**kwargs)
        cpus = int(ray.cluster_resources().get("CPU", 0))
        self.limit = workers if workers else None
        self.name = (f"ray (local, {cpus} CPUs)" if local else f"ray ({address}, {cpus} CPUs)")

    def map(self, fn: Callable, args: list[tuple]) -> Iterator[tuple[int, Any, str]]:
        ray = self.ray
        remote = ray.remote(num_cpus=1, max_retries=0)(fn)
        pending: dict[Any, int] = {}
        todo = list(enumerate(args))
        while todo or pending:
            while todo and (self.limit is None or len(pending) < self.limit):
                i, a = todo.pop(0)
                pending[remote.remote(*a)] = i
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                i = pending.pop(ref)
                try:
                    yield i, ray.get(ref), ""
                except Exception as e:  # noqa: BLE001 - a worker died, a lost object
                    yield i, None, f"ray: {_message(e)}"

    def close(self) -> None:
        if self.owned:
            self.ray.shutdown()


# ---------------------------------------------------------------------------------- batch

def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def run_batch(manifest: str | Path, *, workers: int | None = None,
              ray_address: str | None = None, use_ray: bool | None = None,
              write_video: bool = True,
              say: Callable[[str], None] | None = _stderr) -> BatchResult:
    """Run every row of a manifest and write ``batch_summary.csv`` beside it.

    Args:
        manifest: The manifest (CSV or JSON lines, :func:`read_manifest`).
        workers: Rows at once: a local Ray's ``num_cpus`` (default: the CPU count), on a
            cluster the most tasks in flight (default: no limit). Without Ray it must be
            None or 1.
        ray_address: A Ray cluster's address (``ray.init(address=...)``; ``auto``: the
            one this machine belongs to); None or ``local``: a local Ray.
        use_ray: Run the rows as Ray tasks; None: where ``ray`` is installed (or an
            address is given), else one after another.
        write_video: Write each run's ``masked.mp4`` (where the recording has a video).
        say: Where the progress lines go (one per calibration and per finished row);
            None: nowhere.

    Returns:
        The rows' results; ``exit_code`` is 1 when any row failed.

    Raises:
        InputFileError: A bad manifest (nothing is run).
        ValueError: Ray asked for but not installed, or a bad ``workers``.
    """
    t_start = time.perf_counter()
    manifest = Path(manifest)
    rows = read_manifest(manifest)
    say = say or (lambda _text: None)
    if workers is not None and workers < 1:
        raise ValueError(f"--workers must be at least 1, got {workers}")
    if use_ray is None:
        use_ray = ray_address is not None or ray_available()
    if use_ray and not ray_available():
        raise ValueError("Ray is not installed: pip install 'optincam[ray]' (or run "
                         "without --ray, one row after another)")
    if not use_ray and ray_address is not None:
        raise ValueError("a Ray address was given with Ray turned off")
    if not use_ray and workers not in (None, 1):
        raise ValueError(f"{workers} workers need Ray (pip install 'optincam[ray]'); "
                         "without it rows run one after another")
    executor = _Ray(ray_address, workers) if use_ray else _Sequential()
    results: dict[int, RowResult] = {}
    try:
        say(f"batch: {len(rows)} rows from {manifest} ({executor.name})")
        cal_errors = _calibrate(rows, executor, say)
        todo = []
        for r in rows:
            err = cal_errors.get(_norm(r.calibration))
            if err is not None:
                results[r.row] = RowResult(r.row, r.line, str(r.recording), str(r.out),
                                           "failed", error=err)
                _say_row(say, results[r.row], len(results), len(rows))
            else:
                todo.append(r)
        for i, value, err in executor.map(process_row, [(r, write_video) for r in todo]):
            r = todo[i]
            res = value if value is not None else RowResult(
                r.row, r.line, str(r.recording), str(r.out), "failed", error=err)
            results[r.row] = res
            _say_row(say, res, len(results), len(rows))
    finally:
        executor.close()
    ordered = [results[r.row] for r in rows]
    summary_path = write_summary(manifest.resolve().parent / SUMMARY_NAME, ordered)
    counts = {s: sum(r.status == s for r in ordered) for s in ("ok", "skipped", "failed")}
    return BatchResult(ordered, summary_path, executor.name,
                       round(time.perf_counter() - t_start, 3), counts)


def _norm(p: Path) -> Path:
    return Path(os.path.normpath(p))


def _calibrate(rows: list[BatchRow], executor: _Sequential | _Ray,
               say: Callable[[str], None]) -> dict[Path, str]:
    """Calibrate each missing calibration that a row's walk makes (once each); the errors
    by calibration path."""
    jobs: dict[Path, Path] = {}
    for r in rows:
        if r.walk is not None and not r.calibration.is_file():
            jobs.setdefault(_norm(r.calibration), r.walk)
    errors: dict[Path, str] = {}
    cals = list(jobs)
    for i, value, err in executor.map(calibrate_task, [(jobs[c], c) for c in cals]):
        cal = cals[i]
        seconds, error = value if value is not None else (0.0, err)
        if error:
            errors[cal] = f"calibration of {jobs[cal]} failed: {error}"
            say(f"  calibrate {jobs[cal]} -> {cal}: failed ({error})")
        else:
            say(f"  calibrate {jobs[cal]} -> {cal}: ok ({seconds:.1f} s)")
    return errors


def _say_row(say: Callable[[str], None], r: RowResult, n: int, total: int) -> None:
    width = len(str(total))
    head = f"  [{n:{width}d}/{total}] row {r.row} {Path(r.recording).name}:"
    if r.status == "failed":
        say(f"{head} failed after {r.seconds:.1f} s: {r.error}")
        return
    what = "done before, skipped" if r.status == "skipped" else "ok"
    extra = f", recall {r.recall:.3f}" if r.recall is not None else ""
    say(f"{head} {what} ({r.seconds:.1f} s; {r.revealed_tracklets} revealed tracklets, "
        f"{r.fps} fps{extra})")


def write_summary(path: Path, rows: Iterable[RowResult]) -> Path:
    """Write ``batch_summary.csv`` atomically."""
    from optincam.io.csvio import write_text_atomic

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(SUMMARY_COLUMNS)
    for r in rows:
        w.writerow(r.as_csv_row())
    return write_text_atomic(path, buf.getvalue())


def format_summary(result: BatchResult) -> str:
    """The summary table, as text."""
    head = ("row", "recording", "status", "seconds", "revealed", "fps", "error")
    body = [(str(r.row), Path(r.recording).name, r.status, f"{r.seconds:.2f}",
             "" if r.revealed_tracklets is None else str(r.revealed_tracklets),
             "" if r.fps is None else str(r.fps), r.error) for r in result.rows]
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(len(head) - 1)]
    lines = []
    for cells in [head, *body]:
        lines.append("  ".join(c.ljust(w) for c, w in zip(cells[:-1], widths, strict=True))
                     + ("  " + cells[-1] if cells[-1] else ""))
    c = result.counts
    lines.append(f"{c.get('ok', 0)} ok, {c.get('skipped', 0)} skipped, "
                 f"{c.get('failed', 0)} failed in {result.seconds:.1f} s "
                 f"({result.executor}) -> {result.summary_path}")
    return "\n".join(ln.rstrip() for ln in lines)
