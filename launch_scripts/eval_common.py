"""What every ``covis eval NAME`` shares: flags, run folders, provenance, progress, statistics, a pool.

An evaluation module provides ``add_arguments(parser)`` (calling :func:`add_common_arguments`)
and ``run(args) -> BenchReport``. Its run folder (``--out``, default
``runs/eval-NAME-<time>/``) receives ``results.json`` (provenance, configuration, summary
figures and every run's record), ``results.md`` (the tables as markdown, with the command,
seed and commit that produced them) and the PNG figures. ``--publish DIR`` also copies the
markdown and the figures to ``DIR/NAME.md`` and ``DIR/NAME/`` (``docs/results`` for the
committed tables).

Statistics: means with two-sided 95 % Student-t confidence intervals over runs
(:func:`mean_ci`), paired differences by seed (:func:`paired_ci`; the two methods of a seed
share the world, the drift noise and the start), Wilson intervals for rates
(:func:`proportion_ci`).

The pool (:func:`run_tasks`) runs independent runs in worker processes (``spawn``, one numpy /
BLAS thread each so two workers use two cores without oversubscription). Each worker gets one
task at a time, so when a worker dies (a segfault in compiled code, the OOM killer) the pool
knows which task it was running: it restarts the worker and retries that task once, and reports
a task that killed two workers as failed instead of hanging or losing the other results.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import math
import multiprocessing as mp
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any

import numpy as np

from launch_scripts.bench_report import BenchReport, _jsonable
from protocol.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
_SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                      "NUMBA_NUM_THREADS": "1"}


# --- flags -------------------------------------------------------------------------------


def add_common_arguments(parser: argparse.ArgumentParser, *, runs: int, runs_help: str = "") -> None:
    """``--runs --seed --quick --out --publish --workers`` (``runs``: the default number of runs)."""
    parser.add_argument("--runs", type=int, default=None,
                        help=f"runs per setting (default {runs}{'; ' + runs_help if runs_help else ''})")
    parser.add_argument("--seed", type=int, default=0, help="first seed; run k uses seed + k (default 0)")
    parser.add_argument("--quick", action="store_true", help="a CI-sized version (few, short runs)")
    parser.add_argument("--out", default=None, metavar="DIR", help="run folder (default runs/eval-NAME-<time>)")
    parser.add_argument("--publish", default=None, metavar="DIR",
                        help="also copy results.md and the figures to DIR/NAME.md and DIR/NAME/ (e.g. docs/results)")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes (default: one per core, at most 2 on this class of machine)")
    parser.set_defaults(_default_runs=runs)


def runs_of(args: argparse.Namespace, quick_runs: int) -> int:
    """The number of runs per setting: ``--runs``, else ``quick_runs`` with ``--quick``, else the default."""
    n = args.runs if args.runs is not None else (quick_runs if args.quick else args._default_runs)
    if n < 1:
        raise ConfigError("--runs", "must be at least 1")
    return int(n)


def workers_of(args: argparse.Namespace) -> int:
    if args.workers is not None:
        if args.workers < 1:
            raise ConfigError("--workers", "must be at least 1")
        return int(args.workers)
    return max(1, min(2, os.cpu_count() or 1))


# --- run folder and provenance -----------------------------------------------------------


def _git(*argv: str) -> str | None:
    try:
        out = subprocess.run(["git", *argv], cwd=REPO, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.rstrip() if out.returncode == 0 else None


def command_line(name: str, args: argparse.Namespace, argv: Sequence[str] | None = None) -> str:
    """The ``covis eval ...`` command that reproduces this run.

    From the process's own arguments when it is the ``covis`` command (or ``argv`` is given);
    otherwise (called from Python, e.g. a test) rebuilt from the parsed flags.
    """
    if argv is None and (Path(sys.argv[0]).name == "covis" or sys.argv[0].endswith("launch_scripts/cli.py")):
        argv = sys.argv
    if argv is not None:
        return " ".join(shlex.quote(a) for a in ["covis", *list(argv)[1:]] if a)
    parts = ["covis", "eval", name]
    for key, value in vars(args).items():
        if key.startswith("_") or value is None or value is False:
            continue
        flag = "--" + key.replace("_", "-")
        if value is True:
            parts.append(flag)
        elif isinstance(value, (list, tuple)):
            parts += [flag, *(str(v) for v in value)]
        else:
            parts += [flag, str(value)]
    return " ".join(shlex.quote(a) for a in parts)


def provenance(command: str) -> dict[str, Any]:
    """The command, commit (and whether tracked files differ from it), host and start time.

    Outside a git checkout (an exported tree, ``git archive HEAD``, which is how the committed
    tables are produced while others work in the checkout) the commit comes from a ``COMMIT``
    file at the tree's root, written by whoever exported it.
    """
    status = _git("status", "--porcelain", "--untracked-files=no")
    commit = (_git("rev-parse", "HEAD") or "").strip() or None
    source = "git checkout"
    if commit is None and (REPO / "COMMIT").exists():
        commit, status, source = (REPO / "COMMIT").read_text().strip(), "", "exported tree (git archive)"
    return {
        "command": command,
        "commit": commit,
        "source": source,
        "dirty": None if status is None else bool(status),
        "dirty_files": [] if not status else [line[3:] for line in status.splitlines()],
        "python": platform.python_version(),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "started": time.strftime("%Y-%m-%d %H:%M:%S %z"),
    }


@dataclass
class RunFolder:
    """One evaluation's output folder and what it has written so far."""

    name: str
    path: Path
    provenance: dict[str, Any]
    t0: float = field(default_factory=time.perf_counter)
    cpu0: float = field(default_factory=time.process_time)
    figures: list[Path] = field(default_factory=list)

    def save_raw(self, runs: list[dict[str, Any]]) -> Path:
        """The runs' records as soon as they exist (``runs-raw.json``), before any summary or figure
        is made from them, so a long evaluation is never lost to a later failure."""
        p = self.path / "runs-raw.json"
        p.write_text(json.dumps(_jsonable(_plain(runs)), allow_nan=False))
        return p

    def figure_path(self, stem: str) -> Path:
        p = self.path / f"{stem}.png"
        self.figures.append(p)
        return p

    def write(self, report: BenchReport, *, config: dict[str, Any], runs: list[dict[str, Any]],
              seed: int, publish: str | None = None, extra: dict[str, Any] | None = None) -> Path:
        """``results.json`` and ``results.md``; with ``publish`` also copies them (see module doc)."""
        timing = {"wall_s": time.perf_counter() - self.t0, "main_cpu_s": time.process_time() - self.cpu0,
                  "finished": time.strftime("%Y-%m-%d %H:%M:%S %z")}
        doc = {"eval": self.name, "seed": seed, "provenance": self.provenance, "timing": timing, "config": config,
               "summary": report.figures, "notes": report.notes, "figures": [p.name for p in self.figures],
               **(extra or {}), "runs": runs}
        (self.path / "results.json").write_text(json.dumps(_jsonable(_plain(doc)), indent=1, allow_nan=False) + "\n")
        md = self.markdown(report, seed, timing)
        (self.path / "results.md").write_text(md)
        if publish:
            dest = Path(publish)
            (dest / self.name).mkdir(parents=True, exist_ok=True)
            for p in self.figures:
                if p.exists():
                    shutil.copy2(p, dest / self.name / p.name)
            (dest / f"{self.name}.md").write_text(md.replace("](", f"]({self.name}/"))
        return self.path / "results.json"

    def markdown(self, report: BenchReport, seed: int, timing: dict[str, Any]) -> str:
        pv = self.provenance
        dirty = {None: "unknown", False: "clean", True: "dirty: " + ", ".join(pv.get("dirty_files", []))}
        lines = [f"# covis eval {self.name}", "",
                 f"- command: `{pv['command']}`",
                 f"- seed: {seed}",
                 f"- commit: `{pv['commit']}` ({dirty[pv['dirty']]}; {pv.get('source', 'git checkout')})",
                 f"- machine: {pv['machine']}, Python {pv['python']}",
                 f"- started {pv['started']}, took {timing['wall_s'] / 60:.1f} min", ""]
        for t in report.tables:
            lines += [t.render(), ""]
        if report.notes:
            lines += ["Notes:", ""] + [f"- {n}" for n in report.notes] + [""]
        for p in self.figures:
            if p.exists():
                lines += [f"![{p.stem}]({p.name})", ""]
        return "\n".join(lines)


def open_run_folder(name: str, args: argparse.Namespace, argv: Sequence[str] | None = None) -> RunFolder:
    path = Path(args.out or f"runs/eval-{name}-{time.strftime('%Y%m%d-%H%M%S')}")
    path.mkdir(parents=True, exist_ok=True)
    return RunFolder(name, path, provenance(command_line(name, args, argv)))


def _plain(value: Any) -> Any:
    """numpy arrays and non-finite floats made JSON-safe (``_jsonable`` handles scalars and nesting)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (float, np.floating)) and not math.isfinite(float(value)):
        return None
    if hasattr(value, "value") and hasattr(type(value), "__members__"):  # enums
        return value.value
    return value


# --- progress ----------------------------------------------------------------------------


class Progress:
    """A progress line on stderr: done/total, elapsed, estimated time left.

    On a terminal it redraws one line; otherwise (CI logs) it prints a line at most every 10 s
    and at the end, so logs stay short.
    """

    def __init__(self, label: str, total: int, stream=None):
        self.label, self.total, self.done = label, int(total), 0
        self.stream = stream or sys.stderr
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._t0 = time.monotonic()
        self._last = -math.inf
        self.failed = 0

    def advance(self, n: int = 1, *, failed: bool = False, why: str = "") -> None:
        self.done += n
        self.failed += int(failed)
        if failed and why:  # said at once: a long evaluation should not hide a failure until its end
            last = [line for line in why.strip().splitlines() if line.strip()][-1:]
            self.stream.write(f"{self.label}: a run failed: {last[0] if last else why}\n")
        self._draw(final=self.done >= self.total)

    def _draw(self, final: bool) -> None:
        now = time.monotonic()
        if not final and not self._tty and now - self._last < 10.0:
            return
        self._last = now
        el = now - self._t0
        frac = self.done / self.total if self.total else 1.0
        left = el / frac - el if frac > 0 else math.nan
        bar = "#" * int(24 * frac) + "." * (24 - int(24 * frac))
        text = (f"{self.label} [{bar}] {self.done}/{self.total} {_clock(el)} elapsed"
                + (f", ~{_clock(left)} left" if not final and math.isfinite(left) else "")
                + (f", {self.failed} failed" if self.failed else ""))
        self.stream.write(("\r" + text + ("\n" if final else "")) if self._tty else text + "\n")
        self.stream.flush()


def _clock(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s"


# --- statistics --------------------------------------------------------------------------


def t_quantile(level: float, dof: int) -> float:
    from scipy import stats

    return float(stats.t.ppf(0.5 + level / 2.0, dof))


def mean_ci(values: Iterable[float], level: float = 0.95) -> dict[str, float]:
    """Mean and two-sided Student-t interval of the finite values: ``mean, lo, hi, n``."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    n = int(x.size)
    if n == 0:
        return {"mean": math.nan, "lo": math.nan, "hi": math.nan, "n": 0}
    m = float(x.mean())
    if n == 1:
        return {"mean": m, "lo": math.nan, "hi": math.nan, "n": 1}
    half = t_quantile(level, n - 1) * float(x.std(ddof=1)) / math.sqrt(n)
    return {"mean": m, "lo": m - half, "hi": m + half, "n": n}


def paired_ci(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> dict[str, float]:
    """``b - a`` per pair (pairs with a non-finite member are left out), with :func:`mean_ci`,
    plus the relative change of the means in percent (``rel_pct``)."""
    pairs = [(x, y) for x, y in zip(a, b, strict=True)
             if x is not None and y is not None and math.isfinite(x) and math.isfinite(y)]
    d = mean_ci([y - x for x, y in pairs], level)
    ma = float(np.mean([x for x, _ in pairs])) if pairs else math.nan
    d["rel_pct"] = 100.0 * d["mean"] / ma if pairs and ma != 0 else math.nan
    return d


def proportion_ci(k: int, n: int, level: float = 0.95) -> dict[str, float]:
    """Rate ``k / n`` with its Wilson score interval (sensible at 0 % and 100 % too)."""
    if n == 0:
        return {"mean": math.nan, "lo": math.nan, "hi": math.nan, "n": 0}
    from scipy import stats

    z = float(stats.norm.ppf(0.5 + level / 2.0))
    p = k / n
    den = 1.0 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return {"mean": p, "lo": max(0.0, c - h), "hi": min(1.0, c + h), "n": n}


def fmt_ci(ci: dict[str, float], digits: int = 2, scale: float = 1.0) -> str:
    """``"12.34 [11.9, 12.8]"`` (the interval is omitted when undefined)."""
    m = ci["mean"] * scale
    if not math.isfinite(m):
        return "n/a"
    if not math.isfinite(ci["lo"]):
        return f"{m:.{digits}f}"
    return f"{m:.{digits}f} [{ci['lo'] * scale:.{digits}f}, {ci['hi'] * scale:.{digits}f}]"


# --- the pool ----------------------------------------------------------------------------


@dataclass
class TaskOutcome:
    """What :func:`run_tasks` returns per task, in task order."""

    ok: bool
    value: Any = None
    error: str = ""
    attempts: int = 1


def _worker_main(conn, fn) -> None:
    os.environ.update(_SINGLE_THREAD_ENV)
    faulthandler.enable()  # a crash in compiled code prints the Python stack on stderr
    while True:
        try:
            item = conn.recv()
        except EOFError:
            return
        if item is None:
            return
        k, task = item
        try:
            conn.send((k, True, fn(task)))
        except Exception:  # a failing run is reported, not fatal for the evaluation
            conn.send((k, False, traceback.format_exc(limit=8)))


def _describe(task: Any) -> str:
    """A short name of a task for error messages: its world/seed/label fields where it has them."""
    fields = [f"{name}={getattr(task, name)!r}" for name in ("world", "seed", "label") if hasattr(task, name)]
    return ", ".join(fields) if fields else repr(task)[:200]


class _Worker:
    def __init__(self, ctx, fn):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, fn), daemon=True)
        self.proc.start()
        child.close()
        self.task: int | None = None

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(timeout=5.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()


def run_tasks(fn: Callable[[Any], Any], tasks: Sequence[Any], *, workers: int = 2,
              progress: Progress | None = None, max_attempts: int = 2) -> list[TaskOutcome]:
    """``fn(task)`` for every task, in ``workers`` processes (``fn`` must be importable: a
    module-level function); see the module docstring for crashes. With ``workers == 1`` the
    tasks run in this process (exceptions are still caught and reported)."""
    out: list[TaskOutcome | None] = [None] * len(tasks)
    if workers <= 1 or len(tasks) <= 1:
        for k, task in enumerate(tasks):
            try:
                out[k] = TaskOutcome(True, fn(task))
            except Exception:
                out[k] = TaskOutcome(False, error=traceback.format_exc(limit=8))
            if progress is not None:
                progress.advance(failed=not out[k].ok, why=out[k].error)
        return out  # type: ignore[return-value]
    saved = {k: os.environ.get(k) for k in _SINGLE_THREAD_ENV}
    os.environ.update(_SINGLE_THREAD_ENV)  # spawned children inherit it before importing numpy
    ctx = mp.get_context("spawn")
    queue = list(range(len(tasks)))[::-1]
    attempts = [0] * len(tasks)
    pool: list[_Worker] = []
    try:
        pool = [_Worker(ctx, fn) for _ in range(min(workers, len(tasks)))]
        while any(o is None for o in out):
            for w in pool:
                if w.task is None and queue:
                    w.task = queue.pop()
                    attempts[w.task] += 1
                    w.conn.send((w.task, tasks[w.task]))
            busy = [w for w in pool if w.task is not None]
            ready = wait([w.conn for w in busy] + [w.proc.sentinel for w in busy])
            for i, w in enumerate(pool):
                if w.task is None or (w.conn not in ready and w.proc.sentinel not in ready):
                    continue
                reply = None
                if w.conn in ready:
                    try:
                        reply = w.conn.recv()
                    except (EOFError, OSError):  # the worker died mid-task
                        reply = None
                if reply is not None:
                    k, ok, value = reply
                    out[k] = TaskOutcome(True, value, attempts=attempts[k]) if ok else TaskOutcome(
                        False, error=value, attempts=attempts[k])
                    w.task = None
                    if progress is not None:
                        progress.advance(failed=not ok, why="" if ok else value)
                else:
                    w.proc.join(timeout=5.0)
                    if w.proc.is_alive():  # its pipe broke but it lingers: replace it
                        w.proc.kill()
                        w.proc.join()
                    k, code = w.task, w.proc.exitcode
                    if attempts[k] < max_attempts:
                        queue.append(k)
                    else:
                        why = (f"the worker died {attempts[k]} times (last exit code {code}) "
                               f"on task {k}: {_describe(tasks[k])}")
                        out[k] = TaskOutcome(False, error=why, attempts=attempts[k])
                        if progress is not None:
                            progress.advance(failed=True, why=why)
                    pool[i] = _Worker(ctx, fn)
    finally:
        for w in pool:
            w.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return out  # type: ignore[return-value]
