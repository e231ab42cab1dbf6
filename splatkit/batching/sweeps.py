"""Sweeps: the cross product of DetectConfig fields over the instances, as batch tasks.

A grid file is TOML whose keys are DetectConfig fields and whose values are lists (a scalar is a list
of one)::

    masks = ["f", "s", "fs"]
    change_sh_degree = [0, 1, 2, 3]

Runs go to ``OUT/<setting>/<instance>``. Settings that agree on what the reference and candidate
stages read share those stages: each setting's run folder is seeded with hard links of the stage
cache of the first setting with the same upstream fields, and runs only after it, so a sweep over
``change_sh_degree`` trains each 3DGS_ref once. The tables: ``sweep_long.csv`` (instance x setting x
method x metric), ``sweep_pivot.csv`` / ``sweep.md`` (settings x method x {mIoU, F1}, the mean over
instances: the paper's ablation tables) and ``sweep.json`` (both, with provenance).
"""

from __future__ import annotations

import itertools
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from splatkit.batching.ray_runner import run_tasks
from splatkit.batching.tables import METRICS, split_name
from splatkit.batching.tasks import Task, TaskResult, find_instances
from splatkit.change.config import DetectConfig
from splatkit.errors import ConfigError, InputError, MissingInputError

#: Fields the reference stage depends on (and most of what the candidate stage does): settings equal on these
#: share the seeded stage files, and each stage's stamp decides what is reused (``relight`` and ``feature_size``
#: change the candidates, so their stamps reject them).
UPSTREAM_FIELDS = ("ref_iterations", "sh_degree", "max_gaussians", "seed", "init_points", "features", "weights",
                   "downscale", "backend", "device")


def read_grid(path: str | os.PathLike) -> dict[str, list]:
    """The grid of a TOML file: DetectConfig field -> list of values (validated)."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]

    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"--grid file not found: {path}")
    try:
        values = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: not a valid TOML file ({err})") from None
    return check_grid(values, source=str(path))


def check_grid(values: dict[str, Any], source: str = "grid") -> dict[str, list]:
    """``values`` with scalars made lists, checked to be DetectConfig fields with valid values."""
    if not values:
        raise ConfigError(f"{source}: the grid is empty; give DetectConfig fields with lists of values, "
                          'e.g. change_sh_degree = [0, 1, 2, 3]')
    grid = {k: (list(v) if isinstance(v, list) else [v]) for k, v in values.items()}
    for key, options in grid.items():
        if not options:
            raise ConfigError(f"{source}: {key} has an empty list; give at least one value")
        if isinstance(options[0], dict):
            raise ConfigError(f"{source}: {key} is a table; sweep over DetectConfig fields, not [{key}]")
        for value in options:
            DetectConfig.from_dict({key: value}, source=source)  # raises ConfigError naming the field
    return grid


def settings_of(grid: dict[str, list]) -> list[dict[str, Any]]:
    """The cross product of the grid, the first key varying slowest."""
    keys = list(grid)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(grid[k] for k in keys))]


def setting_label(setting: dict[str, Any]) -> str:
    """Folder name of a setting: ``masks=f+change_sh_degree=0``."""
    text = "+".join(f"{k}={'none' if v is None else v}" for k, v in setting.items())
    return "".join(c if c.isalnum() or c in "=+-_." else "_" for c in text)


def sweep_tasks(root, grid: dict[str, list], out: str | os.PathLike, base: DetectConfig, *,
                instances: str = "*") -> list[Task]:
    """One task per (setting, instance); a setting's task is seeded from the first with its upstream fields."""
    out = Path(out).absolute()  # a Ray worker's working directory is not the driver's
    settings = settings_of(grid)
    configs = [DetectConfig.from_dict(s, base=base, source=f"grid setting {setting_label(s)}") for s in settings]
    tasks = []
    for name, source, inf in find_instances(root, instances):
        first: dict[tuple, Path] = {}
        for setting, config in zip(settings, configs):
            run_dir = out / setting_label(setting) / name
            upstream = tuple(repr(getattr(config, f)) for f in UPSTREAM_FIELDS)
            seed = first.setdefault(upstream, run_dir)
            tasks.append(Task(f"{setting_label(setting)}/{name}", source.absolute(), inf and inf.absolute(),
                              run_dir, config, instance=name,
                              setting=setting, seed_from=None if seed == run_dir else seed))
    return tasks


def long_table(results: list[TaskResult]) -> pd.DataFrame:
    """One row per instance x setting x method x metric (setting fields as columns, ``None`` as ``"none"``)."""
    rows = []
    for r in results:
        if r.summary is None:
            continue
        scene, inst = split_name(r.task.instance)
        fields = {k: ("none" if v is None else v) for k, v in r.task.setting.items()}
        for m in r.summary.get("methods", []):
            for metric in METRICS:
                rows.append({"setting": setting_label(r.task.setting), **fields, "scene": scene, "instance": inst,
                             "method": m["method"], "metric": metric, "value": m[metric]})
    return pd.DataFrame(rows)


def pivot_table(long: pd.DataFrame, keys: list[str]) -> pd.DataFrame:
    """Settings (rows, by grid field) x method x {miou, mf1} (columns): the mean over instances."""
    part = long[long["metric"].isin(["miou", "mf1"])]
    methods = list(dict.fromkeys(part["method"]))
    wide = part.pivot_table(index=keys, columns=["method", "metric"], values="value", aggfunc="mean", sort=False)
    return wide.reindex(columns=[(m, k) for m in methods for k in ("miou", "mf1")])


@dataclass
class SweepResult:
    """A sweep's tasks (``results``), its long table, the pivot and its wall time."""

    results: list[TaskResult]
    long: pd.DataFrame
    pivot: pd.DataFrame
    seconds: float

    @property
    def failed(self) -> list[TaskResult]:
        return [r for r in self.results if not r.ok]


def write_sweep_tables(result: SweepResult, out: Path, grid: dict[str, list], base: DetectConfig) -> None:
    """``sweep_long.csv``, ``sweep_pivot.csv``, ``sweep.md`` and ``sweep.json`` in ``out``."""
    from splatkit.eval import to_markdown
    from splatkit.io import write_json_atomic, write_text_atomic
    from splatkit.provenance import provenance

    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "sweep_long.csv", result.long.to_csv(index=False))
    flat = result.pivot.copy()
    flat.columns = [f"{m} {k}" for m, k in flat.columns]
    flat = flat.reset_index()
    write_text_atomic(out / "sweep_pivot.csv", flat.to_csv(index=False))
    n = result.long["instance"].nunique() if not result.long.empty else 0
    md = f"## mIoU / F1 per setting (mean over {n} instance(s))\n\n" + to_markdown(flat.round(3))
    write_text_atomic(out / "sweep.md", md + "\n")
    prov = provenance(base)
    write_json_atomic(out / "sweep.json", {
        "git_commit": prov["git_commit"], "git_dirty": prov["git_dirty"], "grid": grid,
        "seconds": round(result.seconds, 1), "long": result.long.to_dict(orient="records"),
        "pivot": flat.to_dict(orient="records"),
        "failed": {r.task.name: f"{r.error} (log: {r.task.log_path})" for r in result.failed},
        "provenance": prov})


def sweep(root: str | os.PathLike, grid: dict[str, list] | str | os.PathLike, *, out: str | os.PathLike,
          config: DetectConfig | None = None, instances: str = "*", ray: str = "auto",
          cpus_per_task: int | None = None, memory_per_task: int | None = None, retries: int = 2,
          progress: bool = True) -> SweepResult:
    """Run every setting of ``grid`` on every instance under ``root``; write the sweep tables into ``out``.

    Parameters
    ----------
    root : str or Path
        As for :func:`splatkit.batching.batch`.
    grid : dict or path
        DetectConfig field -> list of values, or a TOML file of them.
    out : str or Path
        Runs go to ``out/<setting>/<instance>``, tables to ``out/sweep.*``.
    config : DetectConfig, optional
        The base every setting changes.
    instances, ray, cpus_per_task, memory_per_task, retries, progress
        As for :func:`splatkit.batching.batch`.
    """
    base = config or DetectConfig()
    grid = check_grid(grid) if isinstance(grid, dict) else read_grid(grid)
    start = time.perf_counter()
    tasks = sweep_tasks(root, grid, out, base, instances=instances)
    results = run_tasks(tasks, ray=ray, cpus_per_task=cpus_per_task, memory_per_task=memory_per_task,
                        retries=retries, progress=progress)
    long = long_table(results)
    pivot = pivot_table(long, list(grid)) if not long.empty else pd.DataFrame()
    result = SweepResult(results, long, pivot, time.perf_counter() - start)
    write_sweep_tables(result, Path(out), grid, base)
    return result


__all__ = ["sweep", "SweepResult", "read_grid", "check_grid", "settings_of", "setting_label", "sweep_tasks",
           "long_table", "pivot_table", "write_sweep_tables", "UPSTREAM_FIELDS"]
