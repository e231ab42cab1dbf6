"""``splatkit bench suite``: the paper's Table 3 on a PASLCD-layout root (real or synthetic).

A :func:`splatkit.batching.batch` with the suite's settings: ``detect`` on every instance (in this process
or on Ray; stage caches make re-runs resume), then mIoU and F1 per scene and instance for Feature
Diff, per-view F&S and Change-3DGS (+aug, +alpha), with the averages and the relative loss of
Instance_2 (different lighting) and, where the suite has it, Instance_3 (harsh relighting) against
Instance_1 (:mod:`splatkit.batching.tables`).
"""

from __future__ import annotations

from splatkit.commands.batch import add_ray_options, ray_kwargs, report

DESCRIPTION = "run detect on every instance of a PASLCD-layout root and write the Table 3 summary"
#: ``splatkit bench`` adds the DetectConfig flags and passes the parsed configuration as ``args.detect_config``.
DETECT_OPTIONS = True


def add_arguments(p) -> None:
    p.add_argument("root", help="dataset root: <root>/<Scene>/Instance_k")
    p.add_argument("--out", required=True, help="runs go to OUT/<Scene>/<Instance>; tables to OUT/suite.*")
    p.add_argument("--instances", default="*", help="glob on '<Scene>/<Instance>' (default: all)")
    p.add_argument("--tabulate-only", action="store_true",
                   help="run nothing: tabulate the instances of OUT that already have a metrics.json")
    add_ray_options(p)


def run(args) -> int:
    from splatkit.batching import batch
    from splatkit.batching.tables import suite_markdown

    result = batch(args.root, out=args.out, config=args.detect_config, instances=args.instances,
                   progress=not args.quiet, tabulate_only=args.tabulate_only, **ray_kwargs(args))
    if result.long.empty:
        print("no ground truth found: nothing to tabulate")
        return report(result.results)
    print(suite_markdown(result.long))
    print(f"\ntables: {args.out}/suite.md, {args.out}/suite.json")
    return report(result.results)
