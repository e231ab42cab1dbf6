"""Running tasks: in this process one after another, or as Ray tasks on a local or remote cluster.

``ray`` selects where: ``"none"`` (sequential, in-process), ``"local"`` (a Ray instance on this machine),
``"auto"`` (the cluster at ``RAY_ADDRESS`` or one already running here, else local; sequential when
Ray is not installed) or a cluster address (``HOST:6379``, ``ray://HOST:10001``). Both paths call the
same :func:`splatkit.batching.tasks.execute`, so at the same ``cpus_per_task`` they give the same results.

Retries are the driver's, not Ray's (tasks are submitted with ``max_retries=0``): the attempts are then
numbered the same in both modes, and an error in the user's input (a ``SplatkitError``) is reported at
once instead of being retried. A crashed or killed Ray worker surfaces as an exception of ``ray.get``
and is retried like any other failure.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any

from splatkit.batching.progress import BatchProgress
from splatkit.batching.tasks import FAULT_ENV, Task, TaskResult, execute, finished_summary
from splatkit.errors import ConfigError

#: Base memory of one detect run (torch, numba, the feature extractor), bytes.
_BASE_MEMORY = 768 * 1024**2
#: Bytes of working memory per loaded image pixel (images, renders, masks, optimiser state).
_BYTES_PER_PIXEL = 400
_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG")


def estimate_memory(task: Task) -> int:
    """Bytes a task is expected to need (declared to Ray so that it packs tasks onto nodes that fit)."""
    from PIL import Image

    folders = [task.source / "images"] if task.inf_dir is None else [task.source, task.inf_dir]
    images = [p for d in folders if d.is_dir() for p in sorted(d.iterdir()) if p.suffix in _IMAGE_SUFFIXES]
    if not images:
        return _BASE_MEMORY
    with Image.open(images[0]) as im:
        width, height = im.size
    factor = task.config.downscale_for(width)
    return int(_BASE_MEMORY + len(images) * width * height / factor**2 * _BYTES_PER_PIXEL)


class SequentialBackend:
    """Runs each submitted task in this process when it is waited for."""

    slots = 1
    description = "sequential, in this process"

    def __init__(self, cpus_per_task: int | None):
        self.cpus = cpus_per_task or os.cpu_count() or 1
        self._queue: dict[int, tuple[Task, int]] = {}
        self._count = 0

    def submit(self, task: Task, attempt: int) -> int:
        self._count += 1
        self._queue[self._count] = (task, attempt)
        return self._count

    def wait(self, handles: list) -> tuple[Any, dict]:
        handle = handles[0]
        task, attempt = self._queue.pop(handle)
        return handle, execute(task, attempt, self.cpus)

    def close(self) -> None:
        pass


def default_cpus_per_task(node_cpus: list[int], n_tasks: int) -> int:
    """CPUs per Ray task when ``--cpus-per-task`` is not given: the cluster's CPUs shared among the tasks.

    One CPU per task once there are at least as many tasks as CPUs, so that tasks run side by side
    on one thread each rather than one after another on several: a run's numba kernels gain little
    from a second thread at small image sizes (the compositing's tiles are few and uneven, and about a
    fifth of a step is single-threaded torch), so two tasks on one core each keep both cores busy.
    Fewer tasks than CPUs get several threads each, never more than the smallest node's cores.

    Parameters
    ----------
    node_cpus : list of int
        CPUs of each node (0 for a node that takes no tasks, such as a head started with ``--num-cpus 0``).
    n_tasks : int
        Tasks still to run.
    """
    usable = [c for c in node_cpus if c > 0] or [1]
    return max(1, min(min(usable), sum(usable) // max(1, n_tasks)))


class RayBackend:
    """Submits tasks to a Ray cluster, each declaring ``cpus_per_task`` CPUs and its memory estimate."""

    def __init__(self, ray_module, started: bool, cpus_per_task: int | None, memory_per_task: int | None,
                 n_tasks: int = 1):
        self.ray, self.started, self.memory = ray_module, started, memory_per_task
        nodes = [n for n in ray_module.nodes() if n.get("Alive")]
        node_cpus = [int(n["Resources"].get("CPU", 0)) for n in nodes] or [os.cpu_count() or 1]
        self.node_memory = max((int(n["Resources"].get("memory", 0)) for n in nodes), default=0)
        self.cpus = cpus_per_task or default_cpus_per_task(node_cpus, n_tasks)
        if self.cpus > max(node_cpus):
            raise ConfigError(f"--cpus-per-task {self.cpus}: no Ray node has that many CPUs (largest: "
                              f"{max(node_cpus)}); lower it")
        self.slots = max(1, int(sum(node_cpus) // self.cpus))
        self.description = f"Ray, {len(nodes)} node(s), {sum(node_cpus)} CPUs, {self.cpus} per task"
        env = {k: os.environ[k] for k in (FAULT_ENV, "OMP_WAIT_POLICY") if k in os.environ}
        env.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the splatkit command sets it for its own process
        self._remote = ray_module.remote(execute)
        self._env = env

    def submit(self, task: Task, attempt: int):
        memory = self.memory or estimate_memory(task)
        if self.node_memory:
            memory = min(memory, self.node_memory)  # an estimate above every node would never schedule
        options = {"num_cpus": self.cpus, "memory": memory, "max_retries": 0, "retry_exceptions": False,
                   "runtime_env": {"env_vars": self._env}}
        return self._remote.options(**options).remote(task, attempt, self.cpus)

    def wait(self, handles: list) -> tuple[Any, dict]:
        ready, _ = self.ray.wait(handles, num_returns=1)
        try:
            return ready[0], self.ray.get(ready[0])
        except Exception as err:  # noqa: BLE001 -- a crashed, killed or out-of-memory worker
            first = str(err).strip().splitlines()[0] if str(err).strip() else ""
            return ready[0], {"error": f"{type(err).__name__}: {first}", "retryable": True}

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()


def _import_ray():
    try:
        import ray
    except ImportError:
        return None
    return ray


def open_backend(ray: str = "auto", cpus_per_task: int | None = None, memory_per_task: int | None = None,
                 n_tasks: int = 1):
    """The backend ``ray`` selects (see the module docstring), connected and ready for ``n_tasks`` tasks."""
    if cpus_per_task is not None and cpus_per_task < 1:
        raise ConfigError(f"--cpus-per-task must be >= 1; got {cpus_per_task}")
    if ray == "none":
        return SequentialBackend(cpus_per_task)
    module = _import_ray()
    if module is None:
        if ray == "auto":
            print("Ray is not installed: running sequentially (pip install 'splatkit-cd[ray]' for Ray)",
                  file=sys.stderr)
            return SequentialBackend(cpus_per_task)
        raise ConfigError(f"--ray {ray} needs Ray: pip install 'splatkit-cd[ray]' (or use --ray none)")
    if module.is_initialized():
        return RayBackend(module, False, cpus_per_task, memory_per_task, n_tasks)
    local = {"num_cpus": os.cpu_count(), "include_dashboard": False, "log_to_driver": False}
    if ray == "local":
        module.init(address="local", **local)
    elif ray == "auto":
        try:
            module.init(address=os.environ.get("RAY_ADDRESS") or "auto", log_to_driver=False)
        except ConnectionError:
            if os.environ.get("RAY_ADDRESS"):
                raise ConfigError(f"RAY_ADDRESS={os.environ['RAY_ADDRESS']}: no Ray cluster answers there; "
                                  "start one (ray start --head) or unset RAY_ADDRESS") from None
            module.init(address="local", **local)
    else:
        try:
            module.init(address=ray, log_to_driver=False)
        except (ConnectionError, ValueError) as err:
            raise ConfigError(f"--ray {ray}: cannot connect to a Ray cluster there ({err}); give the address "
                              "`ray start --head` printed, or local / none") from None
    return RayBackend(module, True, cpus_per_task, memory_per_task, n_tasks)


def _runnable(task: Task, producers: dict[Path, str], results: dict[str, TaskResult]) -> bool:
    """A task seeded from another's run folder waits until that one has finished (or failed)."""
    producer = producers.get(task.seed_from) if task.seed_from is not None else None
    return producer is None or producer == task.name or producer in results


def _schedule(queue: list[Task], tasks: list[Task], results: dict[str, TaskResult], backend,
              view: BatchProgress, retries: int) -> None:
    producers = {t.run_dir: t.name for t in tasks}
    attempts: dict[str, int] = {}
    inflight: dict[Any, tuple[Task, int, float]] = {}
    while queue or inflight:
        for task in [t for t in queue if _runnable(t, producers, results)]:
            if len(inflight) >= backend.slots:
                break
            queue.remove(task)
            attempt = attempts[task.name] = attempts.get(task.name, 0) + 1
            view.started(task, attempt)
            inflight[backend.submit(task, attempt)] = (task, attempt, time.perf_counter())
        if not inflight:
            raise RuntimeError(f"batch: tasks wait on each other: {', '.join(t.name for t in queue)}")
        handle, outcome = backend.wait(list(inflight))
        task, attempt, start = inflight.pop(handle)
        seconds = time.perf_counter() - start
        if "summary" in outcome:
            results[task.name] = TaskResult(task, "done", outcome["summary"], attempts=attempt, seconds=seconds)
        elif outcome.get("retryable") and attempt <= retries:
            view.retrying(task, attempt, outcome["error"])
            queue.insert(0, task)
        else:
            results[task.name] = TaskResult(task, "failed", error=outcome["error"], attempts=attempt, seconds=seconds)
        if task.name in results:
            view.finish(results[task.name])


def run_tasks(tasks: list[Task], *, ray: str = "auto", cpus_per_task: int | None = None,
              memory_per_task: int | None = None, retries: int = 2, progress: bool = True) -> list[TaskResult]:
    """Run every task not already finished in its run folder; results in the order of ``tasks``.

    Parameters
    ----------
    tasks : list of Task
    ray : str
        ``"none"``, ``"local"``, ``"auto"`` or a Ray cluster address (module docstring).
    cpus_per_task : int, optional
        CPUs each task declares, and its numba / torch threads (default on Ray:
        :func:`default_cpus_per_task`, one per task when there are at least as many tasks as CPUs;
        sequentially: every core of this machine).
    memory_per_task : int, optional
        Bytes each task declares to Ray (default: :func:`estimate_memory`).
    retries : int
        Further attempts of a task that failed (an exception other than bad input, a crashed worker).
    progress : bool
        Print the live view (:class:`~splatkit.batching.progress.BatchProgress`).
    """
    names = [t.name for t in tasks]
    if len(set(names)) != len(names):
        repeated = sorted({n for n in names if names.count(n) > 1})
        raise ConfigError(f"batch: task names must be unique; repeated: {', '.join(repeated)}")
    if retries < 0:
        raise ConfigError(f"--retries must be >= 0; got {retries}")
    results: dict[str, TaskResult] = {}
    queue = []
    for task in tasks:
        summary = finished_summary(task)
        if summary is not None:
            results[task.name] = TaskResult(task, "cached", summary)
        else:
            queue.append(task)
    backend = (open_backend(ray, cpus_per_task, memory_per_task, n_tasks=len(queue)) if queue
               else SequentialBackend(cpus_per_task))
    try:
        with BatchProgress(len(tasks), backend.slots, enabled=progress, interval=2.0) as view:
            if progress:
                print(f"batch: {len(tasks)} task(s), {len(results)} already finished; {backend.description}",
                      file=view.stream, flush=True)
            for result in results.values():
                view.finish(result)
            _schedule(queue, tasks, results, backend, view, retries)
    finally:
        backend.close()
    return [results[t.name] for t in tasks]


__all__ = ["run_tasks", "open_backend", "estimate_memory", "default_cpus_per_task", "SequentialBackend",
           "RayBackend"]
