"""The live view of a batch: tasks done / running / failed, the stage each running one is in, and an ETA.

The stage is read from the run folder (the stage cache's stamps), so it works the same for a task in
this process and for one on a Ray worker that shares the storage. The view prints one line when
something changes, which reads well in a terminal and in a log file alike.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path
from typing import TextIO

from splatkit.batching.tasks import Task, TaskResult

#: The pipeline's cached stages in order (``render`` and the outputs follow the last).
STAGES = ("reference", "candidates", "change", "augment")


def current_stage(run_dir: Path) -> str:
    """The stage after the last one whose stamp is in ``run_dir/cache`` (``"outputs"`` after the last)."""
    cache = run_dir / "cache"
    done = [s for s in STAGES if (cache / f"{s}.json").is_file()]
    if not done:
        return STAGES[0]
    k = STAGES.index(done[-1]) + 1
    return STAGES[k] if k < len(STAGES) else "outputs"


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"


class BatchProgress:
    """Tracks the tasks of a batch and prints their state.

    Parameters
    ----------
    total : int
        Tasks in the batch.
    slots : int
        Tasks that run at once (for the ETA).
    enabled : bool
        Print anything at all.
    stream : file, optional
        Where to print (default: this process's stderr at construction, so that a task redirecting
        ``sys.stderr`` into its log does not capture the view).
    interval : float
        Seconds between looks at the running tasks' stages.
    """

    def __init__(self, total: int, slots: int = 1, *, enabled: bool = True, stream: TextIO | None = None,
                 interval: float = 2.0):
        self.total, self.slots, self.enabled, self.interval = total, max(1, slots), enabled, interval
        self.stream = stream or sys.stderr
        self.start = time.perf_counter()
        self.running: dict[str, tuple[Task, float]] = {}
        self.finished: list[TaskResult] = []
        self._last_line = ""
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ----------------------------------------------------------------------------- events
    def started(self, task: Task, attempt: int = 1) -> None:
        with self._lock:
            self.running[task.name] = (task, time.perf_counter())
        self._print(f"start {task.name}" + (f" (attempt {attempt})" if attempt > 1 else ""))

    def retrying(self, task: Task, attempt: int, error: str) -> None:
        with self._lock:
            self.running.pop(task.name, None)
        self._print(f"retry {task.name} (attempt {attempt} failed: {error})")

    def finish(self, result: TaskResult) -> None:
        with self._lock:
            self.running.pop(result.task.name, None)
            self.finished.append(result)
        what = {"done": f"done {result.seconds:.0f}s", "cached": "read from its run folder",
                "failed": f"FAILED: {result.error} (log: {result.task.log_path})"}[result.status]
        self._print(f"{result.task.name}: {what}")

    # ----------------------------------------------------------------------------- view
    def eta(self) -> float | None:
        """Seconds left: the mean time of the tasks run so far, times the waves still to go."""
        ran = [r.seconds for r in self.finished if r.status == "done"]
        if not ran:
            return None
        left = self.total - len(self.finished)
        return sum(ran) / len(ran) * left / self.slots

    def line(self) -> str:
        """``[3/20 done, 1 failed, 2 running: A/Instance_1 change, ...] ETA 12m30s``."""
        with self._lock:
            failed = sum(r.status == "failed" for r in self.finished)
            running = [f"{name} {current_stage(task.run_dir)}" for name, (task, _) in self.running.items()]
        eta = self.eta()
        head = f"{len(self.finished) - failed}/{self.total} done"
        head += f", {failed} failed" if failed else ""
        head += f", {len(running)} running" + (": " + ", ".join(running) if running else "")
        return f"[{head}] elapsed {_clock(time.perf_counter() - self.start)}" + (
            f", ETA {_clock(eta)}" if eta is not None else "")

    def _print(self, event: str | None = None) -> None:
        if not self.enabled:
            return
        line = self.line()
        if event is None and line.split("] ")[0] == self._last_line.split("] ")[0]:
            return  # nothing new; the clock alone is no reason to print
        self._last_line = line
        print(f"{event}\n  {line}" if event else f"  {line}", file=self.stream, flush=True)

    def _watch(self) -> None:
        while not self._stop.wait(self.interval):
            self._print()

    def __enter__(self) -> BatchProgress:
        if self.enabled:
            self._thread = threading.Thread(target=self._watch, name="batch-progress", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()


__all__ = ["BatchProgress", "current_stage", "STAGES"]
