"""``splatkit demo``: the whole pipeline on a built-in synthetic scene, in a few minutes on a CPU."""

from __future__ import annotations

import argparse
from pathlib import Path

from splatkit.change import DetectConfig
from splatkit.commands.detect import add_detect_options, config_from_args, print_summary

#: Reduced but honest iteration counts (the paper: 7000 / 3000 / 3000).
DEMO_CONFIG = DetectConfig(ref_iterations=2000, change_iterations=1000, aug_iterations=600, max_gaussians=40_000)
DEMO_SCENE = "Cantina"


def ensure_demo_instance(data_root: Path, scene: str = DEMO_SCENE, seed: int = 0) -> Path:
    """Generate (once) one scene of the synthetic PASLCD-like suite and return its Instance_1."""
    from splatkit.synth.generate import SUITES, generate_scene

    instance = data_root / scene / "Instance_1"
    if not (instance / "scene.json").is_file():
        print(f"generating the synthetic scene {scene} into {data_root} ...")
        generate_scene(scene, data_root, SUITES["paslcd-like"], seed=seed)
    return instance


def handler(args) -> int:
    import splatkit

    out = Path(args.out)
    config = config_from_args(args, base=DEMO_CONFIG)
    instance = ensure_demo_instance(Path(args.data), args.scene, config.seed)
    print(f"running MV-3DCD on {instance} with {config.ref_iterations}/{config.change_iterations}/"
          f"{config.aug_iterations} iterations and the {config.features} features -> {out}")
    result = splatkit.detect(instance, out=out, config=config, progress=not args.quiet)
    print_summary(result.summary, out)
    print(f"export the change-coloured model for a viewer: splatkit export {out} --format heatmap-splat")
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="run the pipeline on a built-in synthetic scene and print the metrics",
        description="Generate one synthetic PASLCD-like scene (cached under --data), run `splatkit detect` on its "
                    f"Instance_1 with reduced iteration counts ({DEMO_CONFIG.ref_iterations}/"
                    f"{DEMO_CONFIG.change_iterations}/{DEMO_CONFIG.aug_iterations} instead of 7000/3000/3000, "
                    f"at most {DEMO_CONFIG.max_gaussians} Gaussians) "
                    "and the offline EfficientNet-Lite0 features, print the metrics table and where the masks, "
                    "figures and PLY are.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--data", default="datasets/demo", help="where the synthetic scene is generated")
    p.add_argument("--scene", default=DEMO_SCENE, help="one of the PASLCD scene names")
    add_detect_options(p)
    p.set_defaults(func=handler)
