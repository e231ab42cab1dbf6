"""``splatkit bench change-types``: the command line of :func:`splatkit.bench.change_types.bench_change_types`."""

from __future__ import annotations

DESCRIPTION = "pixel recall per change type (add, remove, move, recolour, decals) of runs on the synthetic suite"


def add_arguments(p) -> None:
    """Register the command-line options of ``splatkit bench change-types`` on parser ``p``."""
    p.add_argument("runs_root", metavar="RUNS_ROOT", help="runs: RUNS_ROOT/<Scene>/<Instance> (splatkit batch --out)")
    p.add_argument("--suite", required=True,
                   help="the synthetic suite the runs were made on: SUITE/<Scene>/<Instance>/scene.json")
    p.add_argument("--suite-config", default="paslcd-like",
                   help="generator configuration the suite was written with (default: %(default)s)")
    p.add_argument("--instances", default="*/*", help="glob on '<Scene>/<Instance>' (default: all)")
    p.add_argument("--json", default="benchmarks/results/change_types.json",
                   help="result JSON; the markdown table goes next to it (default: %(default)s)")


def run(args) -> int:
    from pathlib import Path

    from splatkit.bench.change_types import bench_change_types, recall_table
    from splatkit.eval import to_markdown

    table = bench_change_types(args.runs_root, args.suite, instances=args.instances, suite=args.suite_config,
                               json_path=args.json)
    print(to_markdown(recall_table(table).round(3)))
    print(f"wrote {args.json} and {Path(args.json).with_suffix('.md')}")
    return 0
