"""``splatkit bench raster``: the command line of :func:`splatkit.bench.raster.bench_raster`."""

from __future__ import annotations

import os
import sys

DESCRIPTION = "rasterizer forward+backward time and peak RSS, numba vs torch (fresh process per case)"


def add_arguments(parser) -> None:
    from splatkit.bench.raster import BACKENDS, COUNTS, SIZES

    parser.add_argument("--json", metavar="OUT", help="write the rows as JSON here")
    parser.add_argument(
        "--sizes", default=",".join(f"{w}x{h}" for w, h in SIZES), help="e.g. 240x135,480x270"
    )
    parser.add_argument("--counts", default=",".join(str(c) for c in COUNTS), help="numbers of Gaussians")
    parser.add_argument("--backends", default=",".join(BACKENDS))
    parser.add_argument("--repeats", type=int, default=7, help="timed calls per case (numba)")
    parser.add_argument(
        "--torch-repeats", type=int, default=2, help="timed calls per case for the slow reference"
    )
    parser.add_argument("--cores", type=int, default=2, help="cores for the FLOP-based limit")
    parser.add_argument(
        "--omp-wait-policy",
        default="PASSIVE",
        help="OMP_WAIT_POLICY of the worker processes ('inherit' keeps yours). torch and numba "
        "each run an OpenMP pool; with the default active wait, idle threads of one spin "
        "on the cores the other needs, which costs 2-7x on a busy 2-core machine",
    )


def command_line() -> str:
    """The command recorded with the results: ``splatkit bench raster`` and the flags as typed."""
    return "splatkit bench raster " + " ".join(sys.argv[3:]) if len(sys.argv) > 3 else "splatkit bench raster"


def run(args) -> int:
    from splatkit.bench.raster import bench_raster

    sizes = [(int(w), int(h)) for w, h in (s.split("x") for s in args.sizes.split(","))]
    counts = [int(c) for c in args.counts.split(",")]
    bench_raster(sizes, counts, args.backends.split(","), repeats=args.repeats, torch_repeats=args.torch_repeats,
                 cores=args.cores, omp_wait_policy=args.omp_wait_policy, json_path=args.json,
                 command=command_line(), progress=True)
    if args.json:
        print(f"wrote {args.json} and {os.path.splitext(args.json)[0] + '.md'}")
    return 0
