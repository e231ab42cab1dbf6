"""Many scenes, many settings: :func:`batch` runs ``detect`` on every instance, :func:`sweep` over a grid.

Each instance (and setting) is one task: in this process one after another (``ray="none"``), or a Ray
task on this machine or a cluster (``ray="local"``, ``"auto"``, an address), with the same results at
the same ``cpus_per_task`` (whose default differs: every core in-process, shared among the tasks on Ray).
Re-running the same call resumes: finished runs are read from their folders, interrupted ones resume
from their last finished stage.

>>> import splatkit.batching
>>> result = splatkit.batching.batch("datasets/synth-paslcd", out="runs/suite", ray="local")  # doctest: +SKIP
>>> result.table                                   # the paper's Table 3 layout  # doctest: +SKIP
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field

import pandas as pd

from splatkit.batching.ray_runner import run_tasks
from splatkit.batching.tables import lighting_losses, paper_table, suite_table, write_suite_tables
from splatkit.batching.tasks import Task, TaskResult, make_tasks
from splatkit.change.config import DetectConfig
from splatkit.errors import ConfigError


@dataclass
class BatchResult:
    """What a batch produced.

    Attributes
    ----------
    results : list of TaskResult
        One per task, in order (``status``: done, cached or failed).
    long : DataFrame
        One row per instance and method (``suite_long.csv``).
    seconds : float
        Wall time.
    record : dict
        What ``suite.json`` holds.
    """

    results: list[TaskResult]
    long: pd.DataFrame
    seconds: float
    record: dict = field(default_factory=dict)

    @property
    def failed(self) -> list[TaskResult]:
        return [r for r in self.results if not r.ok]

    @property
    def table(self) -> pd.DataFrame:
        """The paper's layout: scene/instance rows and averages, method x {miou, mf1} columns."""
        return paper_table(self.long) if not self.long.empty else pd.DataFrame()

    @property
    def loss(self) -> pd.DataFrame:
        """Relative loss (%) of each lighting instance against Instance_1, per method and lighting."""
        return lighting_losses(self.long) if not self.long.empty else pd.DataFrame()


def summaries_of(results: list[TaskResult]) -> list[dict]:
    """The ``metrics.json`` of each finished task, named as the tables name it."""
    return [{**r.summary, "instance": r.task.instance} for r in results if r.summary is not None]


def _recorded(tasks: list[Task]) -> list[TaskResult]:
    """Tasks whose run folder has a ``metrics.json`` (whatever its configuration), read."""
    out = []
    for task in tasks:
        path = task.run_dir / "metrics.json"
        if path.is_file():
            out.append(TaskResult(task, "cached", json.loads(path.read_text())))
    return out


def batch(root: str | os.PathLike, *, out: str | os.PathLike, config: DetectConfig | None = None,
          instances: str = "*", ray: str = "auto", cpus_per_task: int | None = None,
          memory_per_task: int | None = None, retries: int = 2, progress: bool = True,
          tabulate_only: bool = False) -> BatchResult:
    """Run :func:`splatkit.detect` on every instance under ``root`` and write the suite tables into ``out``.

    Parameters
    ----------
    root : str or Path
        A folder searched recursively for PASLCD instances, one instance, or a CSV ``name,ref_dir,inf_dir``
        of raw photo folder pairs (:func:`splatkit.batching.tasks.find_instances`).
    out : str or Path
        Runs go to ``out/<name>`` (each with ``batch.log``), tables to ``out/suite.*``.
    config : DetectConfig, optional
        The configuration of every run.
    instances : str
        Glob on the instance names (``"Cantina/*"``).
    ray : str
        ``"none"`` (sequential, in-process), ``"local"``, ``"auto"`` or a Ray cluster address.
    cpus_per_task, memory_per_task : int, optional
        Resources each task declares (:func:`splatkit.batching.ray_runner.run_tasks`).
    retries : int
        Further attempts of a failed task.
    progress : bool
        The live view on stderr.
    tabulate_only : bool
        Run nothing: tabulate the runs of ``out`` that have a ``metrics.json``.

    Returns
    -------
    BatchResult
        Failed tasks are in ``result.failed`` (with their error and ``task.log_path``), not raised.
    """
    config = config or DetectConfig()
    if not isinstance(config, DetectConfig):
        raise ConfigError(f"config must be a DetectConfig, got {type(config).__name__}")
    start = time.perf_counter()
    tasks = make_tasks(root, out, config, instances=instances)
    if tabulate_only:
        results = _recorded(tasks)
    else:
        results = run_tasks(tasks, ray=ray, cpus_per_task=cpus_per_task, memory_per_task=memory_per_task,
                            retries=retries, progress=progress)
    seconds = time.perf_counter() - start
    summaries = summaries_of(results)
    failed = {r.task.name: f"{r.error} (log: {r.task.log_path})" for r in results if not r.ok}
    record = write_suite_tables(summaries, out, root=str(root), seconds=seconds, config=config, failed=failed)
    return BatchResult(results, suite_table(summaries), seconds, record)


def sweep(*args, **kwargs):
    """Run a grid of settings over the instances (:func:`splatkit.batching.sweeps.sweep`)."""
    from splatkit.batching.sweeps import sweep as run_sweep

    return run_sweep(*args, **kwargs)


__all__ = ["batch", "sweep", "BatchResult", "Task", "TaskResult", "summaries_of"]
