"""``splatkit detect``: change masks for every inference view of an instance (the MV-3DCD pipeline)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from splatkit.change import CHANGE_SCHEDULES, CHANGE_TARGETS, INIT_POINTS, DetectConfig

EPILOG = """examples:
  splatkit detect datasets/synth-paslcd/Cantina/Instance_1 --out runs/cantina1
  splatkit detect PASLCD/Garden/Instance_2 --out runs/garden2 \\
      --downscale 8 --features dinov2_vitl14 --weights ~/dinov2-large
  splatkit detect --ref-images before/ --inf-images after/ --out runs/mine     (SfM with pycolmap first)
  ablations: --masks f | --masks s | --no-aug | --no-alpha | --sh-degree-change 3 | --masks external:DIR
"""


def add_detect_options(p: argparse.ArgumentParser) -> None:
    """Options shared by ``detect``, ``demo`` and ``bench suite``."""
    g = p.add_argument_group("method (defaults: the paper's)")
    g.add_argument("--ref-iters", type=int, default=7000, help="3DGS_ref iterations (default 7000)")
    g.add_argument("--change-iters", type=int, default=3000, help="Change-3DGS_inf iterations (default 3000)")
    g.add_argument("--aug-iters", type=int, default=3000, help="augmented change fine-tune iterations (3000)")
    g.add_argument("--masks", default="fs", help="candidate masks: fs (default), f, s, or external:DIR")
    g.add_argument("--features", default="efficientnet_lite0",
                   help="feature extractor: efficientnet_lite0 (offline default), dinov2_vitl14 (paper), "
                        "dinov2_vitb14, dinov2_vits14")
    g.add_argument("--weights", default=None, help="local folder with the extractor's weights (DINOv2)")
    g.add_argument("--no-aug", action="store_true", help="skip the reference-pose augmentation (stage 4)")
    g.add_argument("--no-alpha", action="store_true", help="do not filter the change mask by alpha >= 0.5")
    g.add_argument("--sh-degree-change", type=int, default=0, help="SH degree of the change value (paper: 0)")
    g.add_argument("--downscale", default="auto",
                   help="image downscale factor K, or 'auto' (smallest K with width/K <= 320; the paper trains "
                        "PASLCD at 1/8)")
    g.add_argument("--change-target", choices=CHANGE_TARGETS, default=DetectConfig.change_target,
                   help="fit the change stream to the masks binarised at 0.5 (default) or to their continuous "
                        "values (M_FS in [0.5, 1]; the change value then settles near the 0.5 cut)")
    g.add_argument("--change-schedule", choices=CHANGE_SCHEDULES, default=DetectConfig.change_schedule,
                   help="continue: the change stage takes the steps after the reference's of one 3DGS schedule "
                        "(position lr decaying on, densification from the first step, as the authors' code); "
                        "restart: a fresh schedule from step 1")
    g.add_argument("--hull-seeds", action=argparse.BooleanOptionalAction, default=DetectConfig.hull_seeds,
                   help="before the change stage, add Gaussians in the reference's free space that the candidate "
                        "masks mark in most views (where an object was added; 3DGS_ref has none there)")
    g.add_argument("--change-lr", type=float, default=None,
                   help="learning rate of the change value c̃ (default: the paper's 1.25e-4, scaled up by "
                        "6000 / (change + aug iterations) when a run has fewer change steps than the paper)")
    g.add_argument("--max-gaussians", type=gaussian_budget, default="auto",
                   help="stop densifying beyond this many Gaussians: a number, 'auto' (default: one per pixel of a "
                        "reference image, 32400 at 240x135) or 'none' (unlimited, as 3DGS)")
    g.add_argument("--init-points", choices=INIT_POINTS, default=DetectConfig.init_points,
                   help="initial points of 3DGS_ref: the model's points plus points interpolated between them on "
                        "planar surfaces and confirmed by other views (interpolated, default: SfM points cover "
                        "only the matchable textures), the model's points only (sparse, as 3DGS and the paper), "
                        "or auto: interpolated for an instance written by `splatkit register`, sparse otherwise")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--backend", default="auto", choices=["auto", "torch", "numba"], help="rasterizer backend")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def gaussian_budget(value: str) -> int | str | None:
    """``--max-gaussians``: a positive count, ``auto`` or ``none``."""
    text = str(value).strip().lower()
    if text in ("auto", "none"):
        return None if text == "none" else "auto"
    try:
        count = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, 'auto' or 'none', got {value!r}") from None
    if count <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, 'auto' or 'none', got {value!r}")
    return count


def config_from_args(args) -> DetectConfig:
    return DetectConfig(
        ref_iterations=args.ref_iters, change_iterations=args.change_iters, aug_iterations=args.aug_iters,
        masks=args.masks, features=args.features, weights=args.weights, augment=not args.no_aug,
        alpha_filter=not args.no_alpha, change_sh_degree=args.sh_degree_change, max_gaussians=args.max_gaussians,
        change_lr=getattr(args, "change_lr", None),
        change_target=getattr(args, "change_target", DetectConfig.change_target),
        change_schedule=getattr(args, "change_schedule", DetectConfig.change_schedule),
        hull_seeds=getattr(args, "hull_seeds", DetectConfig.hull_seeds),
        init_points=getattr(args, "init_points", DetectConfig.init_points), seed=args.seed, backend=args.backend,
    )


def resolve_downscale(value: str, instance_dir: Path) -> float:
    """``auto``: the smallest integer K with (image width / K) <= 320."""
    if value != "auto":
        k = float(value)
        if k <= 0:
            raise ValueError(f"--downscale must be positive, got {value}")
        return k
    from splatkit.datasets.colmap import read_model

    cams = read_model(instance_dir / "sparse" / "0").cameras
    width = max(c.width for c in cams) if cams else 320
    return float(max(1, math.ceil(width / 320)))


def run_detect(instance_dir: Path, out: Path, args) -> dict:
    """Load, run the pipeline, write outputs; returns the summary (also in ``out/metrics.json``)."""
    from splatkit.change import Pipeline
    from splatkit.datasets.paslcd import load_instance
    from splatkit.report import write_outputs

    config = config_from_args(args)
    instance = load_instance(instance_dir, downscale=resolve_downscale(args.downscale, instance_dir),
                             skip_unposed=getattr(args, "skip_unposed", False))
    result = Pipeline(instance, out, config, progress=not args.quiet).run()
    return write_outputs(result, instance, out, config)


def print_summary(summary: dict, out: Path) -> None:
    from splatkit.metrics import to_markdown

    print(f"\n{summary['instance']}: {summary['n_reference']} reference / {summary['n_inference']} inference views, "
          f"{summary['n_gaussians']} Gaussians; stage seconds {summary['stage_seconds']}")
    if "psnr" in summary:
        p = summary["psnr"]
        print(f"PSNR: 3DGS_ref {p['reference_3dgs_on_reference_views']:.2f} dB on the reference views, "
              f"Change-3DGS {p['change_3dgs_on_inference_views']:.2f} dB on the inference views")
    if summary.get("empty_candidate_views"):
        print(f"note: {summary['empty_candidate_views']} inference view(s) have empty candidate masks")
    if "methods" in summary:
        import pandas as pd

        print(to_markdown(pd.DataFrame(summary["methods"])[["method", "miou", "mf1", "mean_fp", "mean_fn"]]))
    print(f"\nmasks: {out}/masks/binary  grids: {out}/grid  model: {out}/change_3dgs.ply  metrics: {out}/metrics.json")


def handler(args) -> int:
    out = Path(args.out)
    if args.instance is None:
        if not (args.ref_images and args.inf_images):
            raise ValueError("give an INSTANCE folder, or both --ref-images and --inf-images")
        from splatkit.sfm import register

        result = register(args.ref_images, args.inf_images, out / "instance", matcher=args.matcher,
                          mapper=args.mapper, progress=not args.quiet)
        skipped = result.unregistered("inference")
        if skipped:
            print(f"warning: {len(skipped)} inference image(s) did not register and are skipped: "
                  f"{', '.join(skipped)}", file=sys.stderr)
        instance_dir = result.instance_dir
        args.skip_unposed = True
    else:
        instance_dir = Path(args.instance)
    summary = run_detect(instance_dir, out, args)
    print_summary(summary, out)
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "detect", help="detect changes in an instance (PASLCD layout) or in two raw photo folders",
        description="Run MV-3DCD: fit 3DGS_ref on the reference images, build candidate masks at the inference "
                    "poses, learn the change-aware 3DGS, augment with reference-pose masks, and render the change "
                    "masks. Stages are cached in OUT/cache and skipped on re-run when their inputs are unchanged.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("instance", nargs="?", help="instance folder: images/ (inference names contain 'test'), sparse/0")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--ref-images", help="raw reference photos (instead of INSTANCE): registered with pycolmap")
    p.add_argument("--inf-images", help="raw inference photos (with --ref-images)")
    p.add_argument("--matcher", default="exhaustive", choices=["exhaustive", "sequential", "vocabtree"])
    p.add_argument("--mapper", default="incremental", choices=["auto", "incremental", "global"],
                   help="reference reconstruction with --ref-images (see splatkit register --help)")
    p.add_argument("--skip-unposed", action="store_true",
                   help="skip images without a pose in the model (reported) instead of failing")
    add_detect_options(p)
    p.set_defaults(func=handler)
