"""``splatkit synth``: generate a synthetic change-detection suite in PASLCD layout."""

from __future__ import annotations

import argparse
import time


def parse_size(text: str) -> tuple[int, int]:
    """``"240x135"`` -> ``(240, 135)``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 240x135, got {text!r}") from None
    if w < 8 or h < 8:
        raise argparse.ArgumentTypeError(f"size must be at least 8x8, got {text!r}")
    return w, h


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "synth",
        help="generate the synthetic change-detection benchmark (exact ground truth, PASLCD layout)",
        description="Render procedural before/after scenes with Open3D ray casting and write them in "
        "PASLCD's "
        "layout: <out>/<Scene>/Instance_k/{images,sparse/0,gt_mask,scene.json}. 'paslcd-like' writes the 10 "
        "PASLCD scene names x 2 instances (40 reference + 25 inference views; Instance_2's reference under "
        "different lighting; --lighting harsh adds Instance_3 under a harsh relighting); 'tiny' writes one small "
        "scene for tests. Output is a deterministic function of suite, seed, size and lighting.",
    )
    p.add_argument(
        "--suite",
        choices=["paslcd-like", "tiny"],
        default="paslcd-like",
        help="which suite (default: %(default)s)",
    )
    p.add_argument("--out", required=True, help="output root folder, e.g. datasets/synth-paslcd")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    p.add_argument(
        "--size",
        type=parse_size,
        default=None,
        help="image size WIDTHxHEIGHT (default: 240x135 for paslcd-like, 128x72 for tiny)",
    )
    p.add_argument("--scenes", nargs="+", default=None, metavar="NAME",
                   help="generate only these scenes (default: all; scenes do not depend on each other)")
    p.add_argument("--lighting", choices=["mild", "harsh"], default="mild",
                   help="mild: Instance_1 (same lighting) and Instance_2 (another lighting), as PASLCD; harsh: also "
                        "Instance_3, Instance_1's reference capture relit so that the light's direction and colour "
                        "and the ambient level change and cast shadows move (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=handler)
    return p


def handler(args) -> int:
    from splatkit.synth import generate_suite

    t0 = time.perf_counter()
    root = generate_suite(args.suite, args.out, seed=args.seed, size=args.size, scenes=args.scenes,
                          progress=not args.no_progress, lighting=args.lighting)
    print(f"wrote {args.suite} suite to {root} in {time.perf_counter() - t0:.1f} s")
    return 0
