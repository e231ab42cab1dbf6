"""``splatkit render``: render a 3DGS PLY (and its change map, if any) at the cameras of a scene."""

from __future__ import annotations

from pathlib import Path


def handler(args) -> int:
    from splatkit.change import render_masks, render_views
    from splatkit.datasets.images import save_image, save_mask
    from splatkit.datasets.paslcd import load_instance
    from splatkit.gaussians import Gaussians

    g = Gaussians.load_ply(args.model)
    instance = load_instance(args.cameras, downscale=args.downscale, skip_unposed=True)
    views = {"reference": instance.reference, "inference": instance.inference,
             "all": instance.reference + instance.inference}[args.which]
    if not views:
        raise ValueError(f"{args.cameras}: no {args.which} cameras")
    cams = [v.camera for v in views]
    out = Path(args.out)
    rgb, _, _ = render_views(g, cams, backend=args.backend)
    for cam, image in zip(cams, rgb):
        save_image(out / "rgb" / f"{Path(cam.name).stem}.png", image)
    if g.has_change:
        reference = Gaussians.load_ply(args.reference) if args.reference else None
        maps = render_masks(g, cams, alpha_filter=not args.no_alpha, reference=reference, backend=args.backend)
        for cam, change, binary in zip(cams, maps.change, maps.binary):
            stem = Path(cam.name).stem
            save_image(out / "change" / f"{stem}.png", change[..., None].repeat(3, -1))
            save_mask(out / "mask" / f"{stem}.png", binary >= 0.5)
    print(f"rendered {len(cams)} views of {args.model} into {out}" + (" (rgb, change, mask)" if g.has_change else ""))
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("render", help="render a 3DGS PLY at a scene's cameras (RGB, and change masks)",
                              description="Render MODEL.ply at the cameras of a COLMAP/PASLCD folder into OUT/rgb; "
                                          "change-aware models also write OUT/change and OUT/mask.")
    p.add_argument("model", help="a 3DGS PLY (e.g. RUN/model.ply or RUN/change_3dgs.ply)")
    p.add_argument("--cameras", required=True, help="folder with sparse/0 (and images/ for the names)")
    p.add_argument("--out", required=True)
    p.add_argument("--which", default="all", choices=["all", "reference", "inference"])
    p.add_argument("--downscale", type=float, default=1.0)
    p.add_argument("--reference", default=None,
                   help="3DGS_ref PLY whose alpha filters the change masks, as the paper's (RUN/reference_3dgs.ply "
                        "of a detect run); without it the change model's own alpha is used")
    p.add_argument("--no-alpha", action="store_true", help="do not filter the change masks by alpha >= 0.5")
    p.add_argument("--backend", default="auto", choices=["auto", "torch", "numba"])
    p.set_defaults(func=handler)
