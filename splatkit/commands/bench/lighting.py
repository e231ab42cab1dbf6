"""``splatkit bench lighting``: the command line of :func:`splatkit.bench.lighting.bench_lighting`."""

from __future__ import annotations

DESCRIPTION = "relative mIoU / F1 loss per method of the mild (Instance_2) and harsh (Instance_3) lighting instances"


def add_arguments(p) -> None:
    p.add_argument("runs", nargs="+", help="suite outputs (folders holding suite_long.csv) or suite_long.csv files")
    p.add_argument("--out", default=None, help="also write the table as OUT.csv, OUT.md and OUT.json")


def run(args) -> int:
    from splatkit.bench.lighting import bench_lighting
    from splatkit.eval import to_markdown, write_tables

    table = bench_lighting(args.runs)
    print(to_markdown(table))
    if args.out:
        write_tables(table, args.out)
    return 0
