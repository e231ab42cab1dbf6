"""Diagnostic: the first half of each training stage at half resolution (a resolution schedule).

Resolution schedules (DashGaussian, CVPR 2025) train 3DGS on downscaled images first and keep the
iteration counts. This script patches :func:`splatkit.train._fit` at run time so that the first
``--fraction`` of a fit's steps render every view at half its resolution (the camera resized by 0.5,
image and change target area-averaged, a binary target re-binarised at 0.5, the densification radii
read in the full views' pixels) in the reference and change stages, then runs the paper-length
pipeline on one instance with and without it, back to back, and writes a JSON and a table.

    python benchmarks/scripts/coarse_steps.py datasets/synth-paslcd/Cantina/Instance_1 \
        --out runs/coarse_steps --json benchmarks/results/diagnostics/coarse_steps.json
"""

from __future__ import annotations

import argparse
import inspect
import json
import time
from pathlib import Path

import torch

import splatkit.train as train
from splatkit.api import detect
from splatkit.change import DetectConfig
from splatkit.provenance import provenance


def half_resolution(view: train.TrainView) -> train.TrainView:
    camera = view.camera.resized(0.5)

    def averaged(x):
        if x is None:
            return None
        channels = x if x.dim() == 3 else x[None]
        out = torch.nn.functional.interpolate(channels[None], size=(camera.height, camera.width), mode="area")[0]
        return out if x.dim() == 3 else out[0]

    target = averaged(view.change_target)
    if target is not None and bool(((view.change_target == 0) | (view.change_target == 1)).all()):
        target = (target >= 0.5).to(target.dtype)
    return train.TrainView(camera, averaged(view.image), target)


_EDITS = [  # (text of _fit, replacement): the coarse steps
    ("    last_step = config.start_step + config.iterations\n",
     "    last_step = config.start_step + config.iterations\n"
     "    coarse_until = config.start_step + round(COARSE_FRACTION * config.iterations) if config.train_colors else 0\n"
     "    half_views = {}\n"),
    ("        index = order.pop()\n        view = views[index]\n",
     "        index = order.pop()\n        coarse = step <= coarse_until\n        view = views[index]\n"
     "        if coarse:\n            if index not in half_views:\n"
     "                half_views[index] = half_resolution(view)\n            view = half_views[index]\n"),
    ("stats.add(means2d_grad, out.radii, view.camera.width, view.camera.height)",
     "stats.add(means2d_grad, out.radii * (views[index].camera.width / view.camera.width) if coarse else out.radii, "
     "view.camera.width, view.camera.height)"),
]


def patch_fit(fraction: float) -> None:
    """Replace ``train._fit`` by a copy with coarse steps (the augmentation fine-tune, colours frozen, keeps none)."""
    source = inspect.getsource(train._fit)
    for old, new in _EDITS:
        if old not in source:
            raise RuntimeError(f"splatkit.train._fit no longer contains {old.strip()!r}: update this script")
        source = source.replace(old, new)
    namespace = dict(vars(train), COARSE_FRACTION=fraction, half_resolution=half_resolution)
    exec(compile(source, train.__file__, "exec"), namespace)
    train._fit = namespace["_fit"]


def run(instance_dir: str, run_dir: Path) -> dict:
    start = time.perf_counter()
    result = detect(instance_dir, out=run_dir, config=DetectConfig(), progress=False)
    return {"wall_s": time.perf_counter() - start, "stage_seconds": result.stage_seconds,
            "n_gaussians": result.summary.get("n_gaussians"), "methods": result.summary.get("methods", []),
            "config": result.config.to_dict()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("instance")
    parser.add_argument("--fraction", type=float, default=0.5)
    parser.add_argument("--out", default="runs/coarse_steps")
    parser.add_argument("--json", default="benchmarks/results/diagnostics/coarse_steps.json")
    args = parser.parse_args()
    prov = provenance()
    rows = {"paper (every step at full resolution)": run(args.instance, Path(args.out) / "full")}
    patch_fit(args.fraction)
    rows[f"first {args.fraction:g} of the reference and change steps at half resolution"] = run(
        args.instance, Path(args.out) / "coarse")
    doc = {"instance": args.instance, "fraction": args.fraction, "rows": rows, "provenance": prov}
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2, default=str))
    lines = [f"# Coarse steps on {args.instance} (paper-length, back to back)", "",
             f"`python benchmarks/scripts/coarse_steps.py {args.instance} --fraction {args.fraction:g}` at "
             f"{prov['git_commit'][:12]}{' (dirty)' if prov['git_dirty'] else ''}", "",
             "| run | wall | reference | change | augmentation | full method mIoU / F1 | Change-3DGS mIoU "
             "| Feature Diff mIoU |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, row in rows.items():
        m = {x["method"]: x for x in row["methods"]}
        full, s = m["Change-3DGS +aug +alpha"], row["stage_seconds"]
        lines.append(f"| {name} | {row['wall_s']:.1f} s | {s['reference']:.1f} s | {s['change']:.1f} s | "
                     f"{s['augment']:.1f} s | {full['miou']:.4f} / {full['mf1']:.4f} | "
                     f"{m['Change-3DGS']['miou']:.4f} | {m['Feature Diff']['miou']:.4f} |")
    path.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
