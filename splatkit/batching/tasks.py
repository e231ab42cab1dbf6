"""Batch tasks: one :func:`splatkit.detect` with one :class:`~splatkit.DetectConfig` per instance and setting.

A task runs in whichever process the runner picks (this one, or a Ray worker on another machine), so it
carries only paths and the configuration, and everything it writes goes to its own run folder:
``RUN/batch.log`` (its stdout and stderr), the stage cache and ``RUN/metrics.json``, all written by
temporary file + rename.
"""

from __future__ import annotations

import contextlib
import csv
import fnmatch
import json
import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from splatkit.change.config import DetectConfig
from splatkit.errors import ConfigError, InputError, MissingInputError, SplatkitError

#: ``NAME_GLOB:N`` entries (comma separated): the first N attempts of matching tasks raise (``N=always``: all).
FAULT_ENV = "SPLATKIT_FAULT_INJECT"
#: Fields whose ``"auto"`` value a run replaces by what it decided; ``metrics.json`` records the decision.
_AUTO_FIELDS = ("downscale", "max_gaussians", "init_points")
#: Stage files a run of another setting may reuse (the stamps decide whether it does).
_CACHE_SUFFIXES = (".json", ".ply", ".npy", ".npz")


class InjectedFault(RuntimeError):
    """The failure :data:`FAULT_ENV` asks for (a stand-in for a crash, to test retries)."""


@dataclass(frozen=True)
class Task:
    """One detect run.

    Attributes
    ----------
    name : str
        Unique name, also the run folder below the batch's output (``Scene/Instance_k``, a CSV row's
        name, or ``SETTING/Scene/Instance_k`` in a sweep).
    source : Path
        PASLCD instance folder, or the raw reference photos when ``inf_dir`` is set.
    inf_dir : Path or None
        Raw inference photos (CSV rows).
    run_dir : Path
        The run folder.
    config : DetectConfig
    instance : str
        Name of the instance the tables use (the name without a sweep's setting).
    setting : dict
        The sweep's fields of this task (empty in a batch).
    seed_from : Path or None
        Run folder of the same instance whose finished stage cache is hard-linked in before running.
    """

    name: str
    source: Path
    inf_dir: Path | None
    run_dir: Path
    config: DetectConfig
    instance: str
    setting: dict = field(default_factory=dict)
    seed_from: Path | None = None

    @property
    def log_path(self) -> Path:
        return self.run_dir / "batch.log"


@dataclass
class TaskResult:
    """What became of a task: ``status`` is ``"done"``, ``"cached"`` (read from its run folder) or ``"failed"``."""

    task: Task
    status: str
    summary: dict | None = None
    error: str | None = None
    attempts: int = 0
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status != "failed"


# ------------------------------------------------------------------------------------------ finding
def _is_instance(path: Path) -> bool:
    return (path / "sparse").is_dir() and (path / "images").is_dir()


def find_instances(root: str | os.PathLike, pattern: str = "*") -> list[tuple[str, Path, Path | None]]:
    """``(name, source, inf_dir)`` of every input under ``root``, sorted by name.

    ``root`` is a folder searched recursively for PASLCD instances (folders with ``images/`` and
    ``sparse/``; name = path relative to ``root``), one instance folder, or a CSV file with columns
    ``name,ref_dir,inf_dir`` of raw photo folder pairs (relative paths are relative to the CSV).
    ``pattern`` is a glob on the names.
    """
    root = Path(root)
    if root.is_file():
        found = read_pairs_csv(root)
    elif not root.is_dir():
        raise MissingInputError(f"batch input not found: {root} (give a dataset folder or a name,ref_dir,inf_dir CSV)")
    elif _is_instance(root):
        found = [(f"{root.resolve().parent.name}/{root.resolve().name}", root, None)]
    else:
        dirs = sorted(p for p in root.rglob("sparse") if p.is_dir() and _is_instance(p.parent)
                      and not any(part.startswith(".") for part in p.relative_to(root).parts))
        found = [(p.parent.relative_to(root).as_posix(), p.parent, None) for p in dirs]
        found = [f for f in found if not any(f[0].startswith(g[0] + "/") for g in found)]  # no nested copies
    if not found:
        raise MissingInputError(f"{root}: no instance found (folders with images/ and sparse/, PASLCD layout)")
    chosen = [f for f in found if fnmatch.fnmatch(f[0], pattern)]
    if not chosen:
        raise ConfigError(f"--instances {pattern!r} matches none of {', '.join(f[0] for f in found)}")
    return chosen


def read_pairs_csv(path: Path) -> list[tuple[str, Path, Path | None]]:
    """Rows ``name,ref_dir,inf_dir`` of a CSV file (header required)."""
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        missing = {"name", "ref_dir", "inf_dir"} - set(reader.fieldnames or ())
        if missing:
            raise InputError(f"{path}: the CSV needs a header name,ref_dir,inf_dir; "
                             f"missing {', '.join(sorted(missing))}")
        rows: list[tuple[str, Path, Path | None]] = [
            (r["name"].strip(), path.parent / r["ref_dir"].strip(), path.parent / r["inf_dir"].strip())
            for r in reader]
    names = [r[0] for r in rows]
    bad = sorted({n for n in names if not n or names.count(n) > 1 or n.startswith("/") or ".." in n.split("/")})
    if bad:
        raise InputError(f"{path}: names must be unique relative paths; "
                         f"fix the row(s) named {', '.join(map(repr, bad))}")
    return rows


def make_tasks(root: str | os.PathLike, out: str | os.PathLike, config: DetectConfig, *,
               instances: str = "*") -> list[Task]:
    """One task per input of :func:`find_instances`, running into ``out/<name>``."""
    out = Path(out).absolute()  # a Ray worker's working directory is not the driver's
    return [Task(name, source.absolute(), inf and inf.absolute(), out / name, config, instance=name)
            for name, source, inf in find_instances(root, instances)]


# ------------------------------------------------------------------------------------------ resume
def config_matches(recorded: dict, config: DetectConfig) -> bool:
    """Whether a ``metrics.json`` config (resolved) is what ``config`` resolves to (``"auto"`` fields: any).

    A field the record lacks (a run made before the field existed) matches its default value.
    """
    wanted, defaults = config.to_dict(), DetectConfig().to_dict()
    for key in _AUTO_FIELDS:
        if wanted.get(key) == "auto":
            wanted.pop(key)
    return all(recorded[key] == value if key in recorded else value == defaults.get(key)
               for key, value in wanted.items())


def finished_summary(task: Task) -> dict | None:
    """The task's ``metrics.json`` when it was written with the task's configuration, else None."""
    path = task.run_dir / "metrics.json"
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return summary if config_matches(summary.get("config") or {}, task.config) else None


def seed_cache(source_run: Path, run_dir: Path) -> int:
    """Hard-link the stage files of ``source_run/cache`` into ``run_dir/cache`` (files already there stay).

    Each stage's stamp then decides whether the run reuses it. Safe because the cache replaces a stage
    file by rename, never writing into it. Falls back to copies across file systems. Returns the count.
    """
    import shutil

    src, dst = source_run / "cache", run_dir / "cache"
    if not src.is_dir():
        return 0
    dst.mkdir(parents=True, exist_ok=True)
    n = 0
    for f in sorted(src.iterdir()):
        if f.suffix not in _CACHE_SUFFIXES or ".tmp" in f.name or (dst / f.name).exists():
            continue
        try:
            os.link(f, dst / f.name)
        except OSError:
            shutil.copy2(f, dst / f.name)
        n += 1
    return n


# ------------------------------------------------------------------------------------------ running
def injected_faults(name: str, spec: str | None = None) -> int:
    """Attempts of task ``name`` that :data:`FAULT_ENV` makes fail (0: none)."""
    spec = os.environ.get(FAULT_ENV, "") if spec is None else spec
    for entry in filter(None, (e.strip() for e in spec.split(","))):
        pattern, _, count = entry.rpartition(":")
        if not pattern:
            pattern, count = count, "1"
        if fnmatch.fnmatch(name, pattern):
            return 1 << 30 if count == "always" else int(count)
    return 0


@contextlib.contextmanager
def _threads(n: int | None):
    """numba and torch threads set to ``n`` for the task (restored: sequential tasks share this process)."""
    import numba
    import torch

    if n is None:
        yield
        return
    before = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(n)
    limit = int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]
    numba.set_num_threads(max(1, min(n, limit)))
    try:
        yield
    finally:
        torch.set_num_threads(before[0])
        numba.set_num_threads(before[1])


def execute(task: Task, attempt: int = 1, threads: int | None = None) -> dict[str, Any]:
    """Run ``task`` once, its output appended to ``task.log_path``; never raises.

    Returns ``{"summary": dict}`` or ``{"error": str, "retryable": bool}`` (bad input is not retried).
    """
    import splatkit

    task.run_dir.mkdir(parents=True, exist_ok=True)
    with open(task.log_path, "a", encoding="utf-8") as log, \
            contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        threads_note = f", {threads} thread(s)" if threads is not None else ""
        print(f"=== {task.name}: attempt {attempt}, pid {os.getpid()}{threads_note}, "
              f"{time.strftime('%Y-%m-%d %H:%M:%S')}", flush=True)
        try:
            if attempt <= injected_faults(task.name):
                raise InjectedFault(f"{FAULT_ENV} fails attempt {attempt} of {task.name}")
            if task.seed_from is not None:
                print(f"stage cache seeded with {seed_cache(task.seed_from, task.run_dir)} file(s) "
                      f"of {task.seed_from}", flush=True)
            with _threads(threads):
                summary = splatkit.detect(task.source, task.inf_dir, out=task.run_dir, config=task.config,
                                          progress=True).summary
        except Exception as err:  # noqa: BLE001 -- reported with the log path; the batch goes on
            traceback.print_exc()
            return {"error": f"{type(err).__name__}: {err}", "retryable": not isinstance(err, SplatkitError)}
        print("=== done", flush=True)
    return {"summary": summary}


__all__ = ["Task", "TaskResult", "FAULT_ENV", "InjectedFault", "find_instances", "read_pairs_csv", "make_tasks",
           "config_matches", "finished_summary", "seed_cache", "injected_faults", "execute"]
