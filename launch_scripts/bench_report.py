"""Benchmark and evaluation reports: aligned text tables, or one JSON object.

A report carries the same figures twice: ``tables`` for people and ``figures`` for machines.
Keys in ``figures`` carry their units (``p50_ms``, ``rate_hz``, ``ratio``), and every timed
figure sits beside its in-run baseline as a ratio.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Table:
    title: str
    columns: list[str]
    rows: list[list[Any]] = field(default_factory=list)

    def add(self, *row: Any) -> None:
        self.rows.append(list(row))

    def render(self) -> str:
        cells = [[_fmt(c) for c in row] for row in self.rows]
        widths = [len(c) for c in self.columns]
        for row in cells:
            widths = [max(w, len(c)) for w, c in zip(widths, row, strict=False)]
        line = lambda row: "| " + " | ".join(c.rjust(w) for c, w in zip(row, widths, strict=False)) + " |"  # noqa: E731
        out = [f"### {self.title}", line(self.columns), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
        out += [line(r) for r in cells]
        return "\n".join(out)


@dataclass
class BenchReport:
    name: str
    tables: list[Table] = field(default_factory=list)
    figures: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def render(self) -> str:
        parts = [t.render() for t in self.tables]
        parts += [f"note: {n}" for n in self.notes]
        return "\n\n".join(parts)

    def to_json(self) -> str:
        return json.dumps({"bench": self.name, **_jsonable(self.figures), "notes": self.notes}, indent=2)


def emit(report: BenchReport, *, as_json: bool, stream=None) -> None:
    stream = stream or sys.stdout
    stream.write((report.to_json() if as_json else report.render()) + "\n")
    stream.flush()


def summarize_ms(samples_s) -> dict[str, float]:
    """p50/p95/p99/mean/max of durations given in seconds, reported in milliseconds."""
    a = np.asarray(samples_s, dtype=float) * 1e3
    if a.size == 0:
        return {"p50_ms": math.nan, "p95_ms": math.nan, "p99_ms": math.nan, "mean_ms": math.nan,
                "max_ms": math.nan, "n": 0}
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return {"p50_ms": float(p50), "p95_ms": float(p95), "p99_ms": float(p99),
            "mean_ms": float(a.mean()), "max_ms": float(a.max()), "n": int(a.size)}


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "n/a"
        if value == 0 or 1e-3 <= abs(value) < 1e5:
            return f"{value:.3f}"
        return f"{value:.3e}"
    return str(value)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
