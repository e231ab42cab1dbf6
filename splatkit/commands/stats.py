"""``splatkit stats``: the dataset-statistics figure and table of a PASLCD-layout root."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "stats",
        help="changed-area histogram, change-type distribution and lighting changes of a PASLCD-layout dataset",
        description="Write the paper's supplementary statistics figure for a dataset root (<root>/<Scene>/"
        "Instance_k/gt_mask): <prefix>_area.png (per-image changed area, indoor/outdoor stacked), "
        "<prefix>_types.png (structural vs surface per add/remove/move; needs scene.json as written by "
        "`splatkit synth`), <prefix>_lighting.png (each instance's lighting change: dominant-light angle "
        "and ambient ratio, by lighting change none/mild/harsh; from scene.json), <prefix>_images.csv and <prefix>.md.",
    )
    p.add_argument("root", help="dataset root, e.g. datasets/synth-paslcd")
    p.add_argument("--out", required=True, help="output folder, e.g. figures")
    p.add_argument("--prefix", default="07_dataset_stats", help="file name prefix (default: %(default)s)")
    p.add_argument(
        "--examples",
        metavar="PNG",
        default=None,
        help="also write a figure of example views (reference | inference | ground truth) here",
    )
    p.set_defaults(func=handler)
    return p


def handler(args) -> int:
    from splatkit.datasets.stats import plot_examples, write_report

    paths = write_report(args.root, args.out, prefix=args.prefix)
    print(paths["markdown"].read_text(), end="")
    if args.examples:
        paths["examples"] = plot_examples(args.root, args.examples)
    for kind, path in paths.items():
        print(f"{kind}: {path}")
    return 0
