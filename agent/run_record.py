"""Run records: one JSON object per line, flushed as written.

Each agent writes its steps (timing, plan results, alignment corrections, errors, counters)
to ``<run>/<agent>.jsonl``. Every line is written with a single ``write`` call on an
unbuffered file and ends in a newline, so a process killed at any moment leaves a file whose
every complete line parses; a reader skips at most one torn last line.

Numpy scalars and arrays, enums and dataclasses are converted to plain JSON values;
non-finite floats become ``null`` (JSON has no NaN).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


def to_jsonable(value: Any) -> Any:
    """Plain JSON-compatible version of ``value``."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, enum.Enum):
        return value.value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


class RunRecord:
    """Append-only JSON-lines log of one process."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # O_APPEND + one os.write per line: lines never interleave and are on disk (in the
        # page cache) as soon as write returns, which survives SIGKILL of this process.
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self.lines_written = 0

    def write(self, kind: str, **fields: Any) -> None:
        record = {"kind": kind, **to_jsonable(fields)}
        data = (json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n").encode()
        view = memoryview(data)
        while view:  # regular files write whole, but a signal can interrupt a large write
            view = view[os.write(self._fd, view):]
        self.lines_written += 1

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> RunRecord:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_records(path: str | Path, kind: str | None = None) -> Iterator[dict[str, Any]]:
    """Yield the complete records of a run file, optionally only those of one ``kind``.

    A torn final line (the writer was killed mid-write) is skipped; a torn line anywhere
    else is an error, since the writer never produces one.
    """
    lines = Path(path).read_bytes().split(b"\n")
    last = len(lines) - 1
    for i, line in enumerate(lines):
        if not line:
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if i == last:  # no newline after it: torn by a kill
                return
            raise
        if kind is None or record.get("kind") == kind:
            yield record
