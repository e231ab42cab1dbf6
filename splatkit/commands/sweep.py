"""``splatkit sweep``: a grid of DetectConfig settings over the instances under a root, as batch tasks."""

from __future__ import annotations

import argparse
import textwrap

from splatkit.commands.batch import add_ray_options, ray_kwargs, report
from splatkit.commands.detect import add_detect_options, config_from_args

EPILOG = """grid file (TOML; keys are DetectConfig fields, values lists; the cross product is run):
  masks = ["f", "s", "fs"]
  change_sh_degree = [0, 1, 2, 3]

examples:
  splatkit sweep datasets/synth-paslcd --grid sweep.toml --out runs/ablation --ray local --ref-iters 1500
  splatkit sweep datasets/synth-paslcd --grid sweep.toml --out runs/ablation --ray HEAD:6379

Runs go to OUT/<setting>/<instance>. Settings that agree on the fields the reference and candidate
stages read share those stages (a sweep over change_sh_degree trains each 3DGS_ref once). Tables:
OUT/sweep_long.csv (instance x setting x method x metric), OUT/sweep_pivot.csv and OUT/sweep.md
(setting x method x mIoU/F1, the mean over instances: the paper's ablation tables), OUT/sweep.json.
Flags set the base configuration every setting changes.
"""


def handler(args) -> int:
    from splatkit.batching.sweeps import sweep
    from splatkit.eval import to_markdown

    result = sweep(args.root, args.grid, out=args.out, config=config_from_args(args), instances=args.instances,
                   progress=not args.quiet, **ray_kwargs(args))
    if not result.pivot.empty:
        flat = result.pivot.copy()
        flat.columns = [f"{m} {k}" for m, k in flat.columns]
        print(to_markdown(flat.reset_index().round(3)))
    print(f"\ntables: {args.out}/sweep.md, {args.out}/sweep_long.csv, {args.out}/sweep.json "
          f"({result.seconds:.0f} s)")
    return report(result.results)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "sweep", help="run a grid of DetectConfig settings over the instances (ablations); long table + pivot",
        description=textwrap.fill(
            "Run the cross product of the DetectConfig fields in a TOML grid file over every instance "
            "under ROOT, as batch tasks (in this process or on Ray), sharing the stage caches a setting "
            "does not change, and write the ablation tables.", width=100),
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", help="dataset folder (searched recursively), one instance, or a CSV of "
                                "name,ref_dir,inf_dir")
    p.add_argument("--grid", required=True, metavar="FILE.toml", help="DetectConfig fields with lists of values")
    p.add_argument("--out", required=True, help="runs go to OUT/<setting>/<instance>; tables to OUT/sweep.*")
    p.add_argument("--instances", default="*", help="glob on the instance names (default: all)")
    add_ray_options(p)
    add_detect_options(p)
    p.set_defaults(func=handler)


__all__ = ["add_parser"]
