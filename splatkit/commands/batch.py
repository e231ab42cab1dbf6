"""``splatkit batch``: ``detect`` on every instance under a root (or every row of a CSV), sequentially or on Ray."""

from __future__ import annotations

import argparse
import sys
import textwrap

from splatkit.commands.detect import add_detect_options, config_from_args

EPILOG = """examples:
  splatkit batch datasets/synth-paslcd --out runs/suite --ray local          (this machine, one task per core)
  splatkit batch datasets/synth-paslcd --out runs/suite --ray none           (no Ray: one after another)
  splatkit batch pairs.csv --out runs/site --ray HEAD:6379 --cpus-per-task 8 (a cluster; see docs/CLUSTER.md)
  splatkit batch datasets/synth-paslcd --out runs/suite --instances 'Cantina/*' --ref-iters 1500 --downscale 2

Runs go to OUT/<name> (each with its log, OUT/<name>/batch.log); the tables to OUT/suite_long.csv,
OUT/suite.md (the paper's Table 3 layout) and OUT/suite.json. Re-running the same command resumes:
finished instances (a metrics.json of the same configuration) are read, interrupted ones resume from
their last finished stage. A task that fails is retried (--retries) and then reported with its log;
the others' results are kept and the command exits with status 1.
"""


def add_ray_options(p: argparse.ArgumentParser) -> None:
    """``--ray``, ``--cpus-per-task``, ``--memory-per-task`` and ``--retries`` (also for sweep, bench suite)."""
    g = p.add_argument_group("where tasks run")
    g.add_argument("--ray", default="auto", metavar="auto|local|ADDRESS|none",
                   help="auto (default): the Ray cluster at RAY_ADDRESS or one running here, else a local one "
                        "(sequential when Ray is not installed); local: a Ray instance on this machine; ADDRESS: "
                        "a cluster (HOST:6379 or ray://HOST:10001); none: sequentially in this process")
    g.add_argument("--cpus-per-task", type=int, default=None, metavar="K",
                   help="CPUs each task declares, and its numba/torch threads (default on Ray: the cluster's CPUs "
                        "shared among the tasks, at most the smallest node's cores: one CPU per task, side by side, "
                        "when there are at least as many tasks as CPUs; with --ray none: every core)")
    g.add_argument("--memory-per-task", type=float, default=None, metavar="GB",
                   help="memory each task declares to Ray (default: estimated from the images)")
    g.add_argument("--retries", type=int, default=2, help="further attempts of a failed task (default 2)")


def ray_kwargs(args) -> dict:
    """The keyword arguments of :func:`splatkit.batching.batch` that :func:`add_ray_options` parsed."""
    memory = None if args.memory_per_task is None else int(args.memory_per_task * 1024**3)
    return {"ray": args.ray, "cpus_per_task": args.cpus_per_task, "memory_per_task": memory,
            "retries": args.retries}


def report(results) -> int:
    """Print the failed tasks with their errors and logs; the exit status (1 when any failed)."""
    failed = [r for r in results if not r.ok]
    done = sum(r.status == "done" for r in results)
    cached = sum(r.status == "cached" for r in results)
    print(f"\n{done} run, {cached} read from their run folders, {len(failed)} failed", file=sys.stderr)
    for r in failed:
        print(f"  FAILED {r.task.name} after {r.attempts} attempt(s): {r.error}\n    log: {r.task.log_path}",
              file=sys.stderr)
    return 1 if failed else 0


def handler(args) -> int:
    from splatkit.batching import batch
    from splatkit.batching.tables import suite_markdown

    result = batch(args.root, out=args.out, config=config_from_args(args), instances=args.instances,
                   progress=not args.quiet, **ray_kwargs(args))
    if not result.long.empty:
        print(suite_markdown(result.long))
    else:
        print("no ground truth found: nothing to tabulate")
    print(f"\ntables: {args.out}/suite.md, {args.out}/suite.json ({result.seconds:.0f} s)")
    return report(result.results)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "batch", help="detect on every instance under ROOT (or every row of a CSV) as Ray tasks; suite tables",
        description=textwrap.fill(
            "Run the MV-3DCD pipeline (splatkit detect) on every PASLCD-layout instance found under ROOT, "
            "or on every raw photo folder pair of a CSV file (columns name,ref_dir,inf_dir), each as one "
            "task: in this process, or as Ray tasks on this machine or a cluster, with the same results at the "
            "same --cpus-per-task. "
            "Writes the suite tables (per instance, per scene, per lighting instance).", width=100),
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", help="dataset folder (searched recursively for images/ + sparse/), one instance, "
                                "or a CSV of name,ref_dir,inf_dir")
    p.add_argument("--out", required=True, help="runs go to OUT/<name>; tables to OUT/suite.*")
    p.add_argument("--instances", default="*", help="glob on the instance names, e.g. 'Cantina/*' (default: all)")
    add_ray_options(p)
    add_detect_options(p)
    p.set_defaults(func=handler)


__all__ = ["add_parser", "add_ray_options", "ray_kwargs", "report"]
