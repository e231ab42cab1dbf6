"""``splatkit bench instances``: the command line of :func:`splatkit.bench.instances.bench_instances`."""

from __future__ import annotations

import shlex

DESCRIPTION = "3D change-instance precision / recall of the runs under a root vs the synthetic true boxes"


def add_arguments(p) -> None:
    """Register the command-line options of ``splatkit bench instances`` on parser ``p``."""
    from splatkit.bench.instances import InstanceScoring

    d = InstanceScoring()
    p.add_argument("runs_root", metavar="RUNS_ROOT", help="runs: RUNS_ROOT/<Scene>/<Instance>/change_3dgs.ply")
    p.add_argument("--suite", required=True,
                   help="the synthetic suite the runs were made on: SUITE/<Scene>/<Instance>/scene.json")
    p.add_argument("--out", default="benchmarks/results/instances", help="output stem (.json, .md)")
    p.add_argument("--iou", type=float, default=d.iou, help="3D IoU at which a box matches (default: %(default)s)")
    p.add_argument("--threshold", type=float, default=d.threshold,
                   help="change value at which a Gaussian counts as changed (default: %(default)s)")
    p.add_argument("--min-change-opacity", type=float, default=d.min_change_opacity,
                   help="minimum change opacity of a changed Gaussian (default: %(default)s)")
    p.add_argument("--eps-factor", type=float, default=d.eps_factor,
                   help="DBSCAN radius as a multiple of the median nearest-neighbour spacing of the changed "
                   "Gaussians of each run (default: %(default)s, the export default)")
    p.add_argument("--min-points", type=int, default=d.min_points,
                   help="DBSCAN minimum cluster size (default: %(default)s)")
    p.add_argument("--visible-fraction", type=float, default=d.visible_fraction,
                   help="a true change is visible when it covers more than this fraction of at least one "
                   "inference view (default: %(default)s)")
    p.add_argument("--instances", default="*",
                   help="comma-separated globs on '<Scene>/<Instance>' of the runs to score (default: all)")
    p.add_argument("--exclude", default=None,
                   help="comma-separated globs on '<Scene>/<Instance>' of runs to leave out")
    p.add_argument("--figure", default=None, metavar="PNG",
                   help="also write the qualitative figure (one grid row per scene's Instance_1) here")
    p.add_argument("--figure-view", default=None, metavar="STEM",
                   help="inference view shown in the figure (default: the first grid image by name)")


def command_line(args) -> str:
    """The ``splatkit bench instances`` command that reproduces ``args``, every option spelled out."""
    parts = ["splatkit", "bench", "instances", str(args.runs_root), "--suite", str(args.suite),
             "--out", str(args.out), "--iou", str(args.iou), "--threshold", str(args.threshold),
             "--min-change-opacity", str(args.min_change_opacity), "--eps-factor", str(args.eps_factor),
             "--min-points", str(args.min_points), "--visible-fraction", str(args.visible_fraction)]
    for flag, value in (("--instances", args.instances if args.instances != "*" else None),
                        ("--exclude", args.exclude), ("--figure", args.figure),
                        ("--figure-view", args.figure_view)):
        if value is not None:
            parts += [flag, str(value)]
    return shlex.join(parts)


def run(args) -> int:
    """Score every selected run, write ``OUT.json`` / ``OUT.md`` (and the figure); returns 0."""
    from splatkit.bench.instances import InstanceScoring, bench_instances, markdown, output_stem

    params = InstanceScoring(iou=args.iou, threshold=args.threshold, min_change_opacity=args.min_change_opacity,
                             eps_factor=args.eps_factor, min_points=args.min_points,
                             visible_fraction=args.visible_fraction)
    result = bench_instances(args.runs_root, args.suite, params, out=args.out, instances=args.instances,
                             exclude=args.exclude, figure=args.figure, figure_view=args.figure_view,
                             command=command_line(args), progress=True)
    stem = output_stem(args.out)
    print(markdown(result))
    print(f"wrote {stem}.json and {stem}.md" + (f", figure {args.figure}" if args.figure else ""))
    return 0
