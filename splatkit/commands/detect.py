"""``splatkit detect``: change masks for every inference view of an instance (the MV-3DCD pipeline).

Flags map onto :class:`splatkit.DetectConfig` fields of the same name (``--ref-iterations`` sets
``ref_iterations``); the paper's ablation switches keep their short forms (``--ref-iters``,
``--no-aug``, ``--no-alpha``, ``--sh-degree-change``). Every other field is set in ``--config
FILE.toml``; precedence: defaults < config file < flags.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from splatkit.change import DetectConfig, RegistrationConfig
from splatkit.change.config import BACKENDS, CAMERA_SHARING, DEVICES

EPILOG = """examples:
  splatkit detect --ref-images before/ --inf-images after/ --out runs/mine     (registers them with pycolmap first)
  splatkit detect datasets/synth-paslcd/Cantina/Instance_1 --out runs/cantina1
  splatkit detect PASLCD/Garden/Instance_2 --out runs/garden2 --downscale 8 \\
      --features dinov2_vitl14 --weights ~/dinov2-large
  splatkit detect INSTANCE --out RUN --print-config > my.toml; splatkit detect INSTANCE --out RUN --config my.toml
  ablations: --masks f | --masks s | --no-aug | --no-alpha | --sh-degree-change 3 | --masks external:DIR
"""

#: (flags, DetectConfig field, argparse keywords) of the method options every detect-like command has.
_METHOD_FLAGS: list[tuple[tuple[str, ...], str, dict]] = [
    (("--ref-iterations", "--ref-iters"), "ref_iterations", {"type": int, "help": "3DGS_ref steps (paper: 7000)"}),
    (("--change-iterations", "--change-iters"), "change_iterations",
     {"type": int, "help": "Change-3DGS_inf steps (paper: 3000)"}),
    (("--aug-iterations", "--aug-iters"), "aug_iterations",
     {"type": int, "help": "augmented change fine-tune steps (paper: 3000)"}),
    (("--masks",), "masks", {"help": "candidate masks supervising the change: fs (default), f, s or external:DIR"}),
    (("--features",), "features", {"help": "feature extractor of M_F: efficientnet_lite0 (default), dinov2_vitl14 "
                                           "(the paper's; needs --weights), dinov2_vitb14, dinov2_vits14"}),
    (("--weights",), "weights", {"help": "local weights file or folder of the feature extractor"}),
    (("--feature-size",), "feature_size", {"type": int, "help": "side in pixels of the square images are resized "
                                                                "to for the extractor (default 518, the paper's; "
                                                                "224: ~5x less feature work, coarser masks)"}),
    (("--change-sh-degree", "--sh-degree-change"), "change_sh_degree",
     {"type": int, "help": "SH degree of the change value c̃ (paper: 0)"}),
    (("--downscale",), "downscale", {"type": lambda v: v if v == "auto" else float(v),
                                     "help": "image downscale factor, or auto (default: smallest K with width/K "
                                             "<= 320; the paper trains PASLCD at 1/8)"}),
    (("--max-gaussians",), "max_gaussians", {"help": "densification budget: a count, auto (default: one per "
                                                     "reference pixel) or none (unlimited, as 3DGS)"}),
    (("--relight",), "relight", {"choices": ["none", "affine", "gain", "sh"],
                                 "help": "relight the rendered model to the photos' lighting before comparing "
                                         "(default gain; none is the paper's; see splatkit.relight)"}),
    (("--seed",), "seed", {"type": int, "help": "seed of every random choice (default 0)"}),
    (("--backend",), "backend", {"choices": BACKENDS, "help": "rasterizer (default auto)"}),
    (("--device",), "device", {"choices": DEVICES, "help": "where tensors live (default cpu)"}),
]
_REGISTRATION_FLAGS: list[tuple[tuple[str, ...], str, dict]] = [
    (("--matcher",), "matcher", {"choices": ["exhaustive", "sequential", "vocabtree"],
                                 "help": "image pairs to match (default exhaustive)"}),
    (("--mapper",), "mapper", {"choices": ["incremental", "global", "auto"],
                               "help": "reference reconstruction (default incremental; see splatkit register)"}),
    (("--camera-model",), "camera_model", {"help": "COLMAP camera model before undistortion (SIMPLE_RADIAL)"}),
    (("--camera-sharing",), "camera_sharing", {"choices": CAMERA_SHARING,
                                               "help": "photos sharing a camera: auto (default: one size and one "
                                                       "EXIF camera), single (per set) or per_image"}),
]


def _max_gaussians(value: str) -> int | str | None:
    """``--max-gaussians``: a count, ``auto`` or ``none``."""
    text = value.strip().lower()
    if text in ("auto", "none"):
        return None if text == "none" else "auto"
    try:
        return int(text)
    except ValueError:
        from splatkit.errors import ConfigError

        raise ConfigError(f"--max-gaussians must be a positive integer, auto or none; got {value!r}") from None


def add_detect_options(p: argparse.ArgumentParser, *, registration: bool = False) -> None:
    """The DetectConfig flags shared by ``detect``, ``demo`` and ``batch`` (defaults come from the config)."""
    g = p.add_argument_group("method (DetectConfig fields; the rest in --config FILE.toml)")
    for flags, dest, kwargs in _METHOD_FLAGS:
        g.add_argument(*flags, dest=dest, default=None, **kwargs)
    g.add_argument("--augment", "--aug", dest="augment", action=argparse.BooleanOptionalAction, default=None,
                   help="stage 4, the reference-pose augmentation (default on; --no-aug turns it off)")
    g.add_argument("--alpha-filter", "--alpha", dest="alpha_filter", action=argparse.BooleanOptionalAction,
                   default=None, help="keep change only where 3DGS_ref's alpha >= 0.5 (default on; --no-alpha)")
    g.add_argument("--config", dest="config_file", default=None, metavar="FILE.toml",
                   help="DetectConfig fields (and a [registration] table) from a TOML file")
    if registration:
        r = p.add_argument_group("registration of raw photos (RegistrationConfig fields)")
        for flags, dest, kwargs in _REGISTRATION_FLAGS:
            r.add_argument(*flags, dest=f"registration.{dest}", default=None, **kwargs)
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def config_from_args(args: argparse.Namespace, base: DetectConfig | None = None) -> DetectConfig:
    """The DetectConfig of parsed flags: ``base`` (default: the defaults) < ``--config`` < flags."""
    config = base or DetectConfig()
    if getattr(args, "config_file", None):
        config = DetectConfig.from_toml(args.config_file, base=config)
    values = {dest: getattr(args, dest) for _, dest, _ in _METHOD_FLAGS if getattr(args, dest, None) is not None}
    for dest in ("augment", "alpha_filter"):
        if getattr(args, dest, None) is not None:
            values[dest] = getattr(args, dest)
    if "max_gaussians" in values:
        values["max_gaussians"] = _max_gaussians(values["max_gaussians"])
    reg = {dest: getattr(args, f"registration.{dest}") for _, dest, _ in _REGISTRATION_FLAGS
           if getattr(args, f"registration.{dest}", None) is not None}
    if reg:
        values["registration"] = replace(config.registration, **reg)
    return replace(config, **values)


def print_summary(summary: dict, out: Path) -> None:
    """The run's headline numbers and where its outputs are."""
    from splatkit.eval import to_markdown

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
    print(f"look at it in 3D: splatkit view {out}")


def handler(args) -> int:
    from splatkit.errors import ConfigError

    config = config_from_args(args)
    if args.print_config:
        sys.stdout.write(config.to_toml())
        return 0
    if args.out is None:
        raise ConfigError("--out is required: the run folder to write")
    if args.instance is None and not (args.ref_images and args.inf_images):
        raise ConfigError("give an INSTANCE folder, or both --ref-images and --inf-images")
    if args.instance is not None and (args.ref_images or args.inf_images):
        raise ConfigError("give either an INSTANCE folder or --ref-images/--inf-images, not both")
    import splatkit

    if args.instance is None:
        result = splatkit.detect(args.ref_images, args.inf_images, out=args.out, config=config,
                                 progress=not args.quiet)
    else:
        result = splatkit.detect(args.instance, out=args.out, config=config, progress=not args.quiet,
                                 skip_unposed=args.skip_unposed)
    print_summary(result.summary, Path(args.out))
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "detect", help="detect changes in an instance (PASLCD layout) or in two raw photo folders",
        description="Run MV-3DCD: fit 3DGS_ref on the reference images, build candidate masks at the inference "
                    "poses, learn the change-aware 3DGS, augment with reference-pose masks, and render the change "
                    "masks. Stages are cached in OUT/cache and skipped on re-run when their inputs are unchanged, "
                    "so an interrupted run resumes.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("instance", nargs="?", help="instance folder: images/ (inference names contain 'test'), sparse/0")
    p.add_argument("--out", help="run folder")
    p.add_argument("--ref-images", help="raw reference (before) photos, instead of INSTANCE")
    p.add_argument("--inf-images", help="raw inference (after) photos, with --ref-images")
    p.add_argument("--skip-unposed", action="store_true",
                   help="skip images without a pose in the model (reported) instead of failing")
    p.add_argument("--print-config", action="store_true",
                   help="print the resolved configuration as TOML (for --config) and exit")
    add_detect_options(p, registration=True)
    p.set_defaults(func=handler)


__all__ = ["add_detect_options", "config_from_args", "print_summary", "RegistrationConfig"]
