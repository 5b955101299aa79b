"""The one error type for bad input files."""

from __future__ import annotations

from pathlib import Path


class InputFileError(ValueError):
    """A file that cannot be read as the spec says.

    The message names the file, the line (1-based, counting the header as line 1) where
    known, and the problem, e.g. ``rec/uwb.csv:12: column 'range_m': 'abc' is not a number``.

    Attributes:
        path: The offending file.
        line: 1-based line number, or None when the problem is not tied to one line.
        problem: What is wrong, in words.
    """

    def __init__(self, path: str | Path, problem: str, line: int | None = None) -> None:
        self.path = Path(path)
        self.line = line
        self.problem = problem
        where = f"{self.path}:{line}" if line is not None else f"{self.path}"
        super().__init__(f"{where}: {problem}")

    def __reduce__(self) -> tuple:
        """Picklable (errors cross process pools) with its path, problem and line."""
        return (type(self), (self.path, self.problem, self.line))


class DetectorError(RuntimeError):
    """The person detector raised on a frame: the run stops (a frame without detections
    would silently lose whoever it showed), naming the frame."""
