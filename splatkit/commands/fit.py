"""``splatkit fit``: a plain 3DGS of a scene's reference images, with held-out PSNR / SSIM."""

from __future__ import annotations

import fnmatch
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch


def split_holdout(views: list, every: int = 8) -> tuple[list, list]:
    """Every ``every``-th view (0, 8, 16, ...) is held out, as in the 3DGS evaluation protocol."""
    if every <= 0 or len(views) < 2:
        return views, []
    return [v for i, v in enumerate(views) if i % every], views[::every]


def handler(args) -> int:
    from splatkit.change import render_views
    from splatkit.datasets.images import save_image
    from splatkit.datasets.paslcd import load_instance
    from splatkit.gaussians import Gaussians
    from splatkit.io import write_json_atomic
    from splatkit.train import TrainConfig, TrainView, evaluate, fit

    instance = load_instance(args.scene, downscale=args.downscale, skip_unposed=args.skip_unposed)
    views = instance.reference
    if args.images_glob:
        views = [v for v in views if fnmatch.fnmatch(v.name, args.images_glob)]
    if not views:
        raise ValueError(f"{args.scene}: no reference images to fit (after --images-glob {args.images_glob!r})")
    train, held_out = split_holdout(views, args.holdout_every)

    def as_train(vs):
        return [TrainView(v.camera, torch.from_numpy(v.image()).permute(2, 0, 1).contiguous()) for v in vs]

    from splatkit.train import resolve_device

    cfg = replace(TrainConfig(), iterations=args.iters, seed=args.seed, backend=args.backend,
                  max_gaussians=args.max_gaussians, device=args.device)
    init = Gaussians.from_points(instance.points, instance.colors)
    train_views, held_views = as_train(train), as_train(held_out)
    device = resolve_device(args.device)
    before = evaluate(init.to(device), held_views, backend=args.backend)
    result = fit(init, train_views, cfg, progress=not args.quiet)
    after = evaluate(result.gaussians.to(device), held_views, backend=args.backend)
    out = Path(args.out)
    result.gaussians.save_ply(out / "model.ply")
    if held_out:
        rgb, _, _ = render_views(result.gaussians, [v.camera for v in held_out], backend=args.backend,
                                 device=args.device)
        for view, image in zip(held_out, rgb):
            save_image(out / "renders" / f"{Path(view.name).stem}.png", np.concatenate([image, view.image()], 1))
    metrics = {"scene": str(args.scene), "n_train": len(train), "n_held_out": len(held_out),
               "iterations": args.iters, "n_gaussians": len(result.gaussians),
               "held_out_initial": before, "held_out": after}
    write_json_atomic(out / "metrics.json", metrics)
    print(f"held-out PSNR {after['psnr']:.2f} dB (initial point cloud {before['psnr']:.2f} dB), "
          f"SSIM {after['ssim']:.3f} over {len(held_out)} views; {len(result.gaussians)} Gaussians -> {out}/model.ply")
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "fit", help="fit a 3DGS to a scene's reference images (PASLCD instance or plain COLMAP folder)",
        description="Train 3DGS on the reference images (names without 'test') of SCENE_DIR (images/ + sparse/0), "
                    "holding out every 8th image; writes OUT/model.ply, OUT/renders/ (render | photo) and "
                    "OUT/metrics.json with held-out PSNR and SSIM.")
    p.add_argument("scene", help="folder with images/ and sparse/0")
    p.add_argument("--out", required=True)
    p.add_argument("--iters", type=int, default=7000)
    p.add_argument("--downscale", type=float, default=1.0, help="image downscale factor (the paper uses 8)")
    p.add_argument("--images-glob", default=None, help="only images whose name matches this glob")
    p.add_argument("--holdout-every", type=int, default=8, help="hold out every N-th image (0: none)")
    p.add_argument("--max-gaussians", type=int, default=200_000)
    p.add_argument("--skip-unposed", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", default="auto", choices=["auto", "torch", "numba", "gsplat"],
                   help="rasterizer (default auto: numba on the CPU, gsplat on CUDA when installed, torch otherwise)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda", "auto"],
                   help="where the Gaussians and the optimiser state live (default cpu)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=handler)
