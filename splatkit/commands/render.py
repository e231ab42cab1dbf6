"""``splatkit render``: render a model at a scene's cameras, or a run's change fly-through along a path.

Two forms, told apart by the positional argument:

* ``splatkit render MODEL.ply --cameras DIR --out DIR``: RGB (and, for a change-aware model, the
  change map and mask) at every camera of a COLMAP / PASLCD folder.
* ``splatkit render RUN --path orbit|spiral|interpolate|FILE.json --frames N --video out.mp4``: frames
  of RGB | change overlay | binary mask along a camera path that leaves the captured views, as an
  MP4 and / or PNG frames (``--frames-dir``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from splatkit.errors import ConfigError

EPILOG = """examples:
  splatkit render runs/demo --path orbit --video orbit.mp4
  splatkit render runs/demo --path spiral --frames 240 --video spiral.mp4 --frames-dir spiral_frames
  splatkit render runs/demo --path interpolate --frames 90 --video between_views.mp4
  splatkit render runs/demo --path runs/demo/camera_path.json --frames 120 --video mine.mp4  (saved in the viewer)
  splatkit render runs/demo/change_3dgs.ply --cameras INSTANCE --out renders --reference runs/demo/reference_3dgs.ply
"""


def render_at_cameras(args: argparse.Namespace) -> int:
    """The MODEL.ply form: RGB, change and mask images at a folder's cameras."""
    from splatkit.change import render_masks, render_views
    from splatkit.datasets.images import save_image, save_mask
    from splatkit.datasets.paslcd import load_instance
    from splatkit.gaussians import Gaussians

    if args.cameras is None or args.out is None:
        raise ConfigError(f"render {args.source}: a PLY model needs --cameras DIR and --out DIR (or give a run "
                          "folder with --path to render a fly-through)")
    g = Gaussians.load_ply(args.source)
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
    print(f"rendered {len(cams)} views of {args.source} into {out}" + (" (rgb, change, mask)" if g.has_change else ""))
    return 0


def render_path(args: argparse.Namespace) -> int:
    """The RUN form: a change fly-through video along a camera path."""
    from splatkit.viewer import load_run
    from splatkit.viewer.video import render_run_video

    if args.path is None:
        raise ConfigError(f"render {args.source}: a run folder needs --path orbit|spiral|interpolate|FILE.json")
    if args.video is None and args.frames_dir is None:
        raise ConfigError(f"render {args.source}: give --video OUT.mp4 and/or --frames-dir DIR")
    run = load_run(args.source)
    cameras = render_run_video(run, args.path, n_frames=args.frames, video=args.video, frames_dir=args.frames_dir,
                               fps=args.fps, cmap=args.cmap, backend=args.backend, progress=not args.quiet)
    written = " and ".join(str(p) for p in (args.video, args.frames_dir) if p is not None)
    print(f"rendered {len(cameras)} frames of {args.source} along {args.path} into {written}")
    return 0


def handler(args: argparse.Namespace) -> int:
    source = Path(args.source)
    if source.is_dir():
        return render_path(args)
    if source.suffix.lower() == ".ply" or args.cameras is not None:
        return render_at_cameras(args)
    raise ConfigError(f"render {source}: not a run folder or a .ply file"
                      + ("" if source.exists() else " (no such file or folder)"))


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "render", help="render a 3DGS PLY at a scene's cameras, or a run's change fly-through video along a path",
        description="RUN --path ...: render RGB | change overlay | mask along a camera path (orbit or spiral "
                    "around the scene centre, interpolation through the inference cameras, or a path saved from "
                    "`splatkit view`) to an MP4 and/or PNG frames. MODEL.ply --cameras DIR --out DIR: render at the "
                    "cameras of a COLMAP/PASLCD folder into OUT/rgb; change-aware models also write OUT/change and "
                    "OUT/mask.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", metavar="RUN_OR_MODEL",
                   help="a run folder (from `splatkit detect`) or a 3DGS PLY (e.g. RUN/change_3dgs.ply)")
    fly = p.add_argument_group("fly-through (RUN)")
    fly.add_argument("--path", default=None, help="orbit, spiral, interpolate, or a camera path FILE.json")
    fly.add_argument("--frames", type=int, default=None,
                     help="number of frames (default 120; a FILE.json's own keyframes when not given)")
    fly.add_argument("--video", default=None, help="output MP4 (H.264)")
    fly.add_argument("--frames-dir", default=None, help="also write the frames as PNG files here")
    fly.add_argument("--fps", type=int, default=24, help="video frame rate (default 24)")
    fly.add_argument("--cmap", default="inferno", help="colour map of the change overlay (default inferno)")
    fly.add_argument("--quiet", action="store_true", help="no progress bar")
    cams = p.add_argument_group("at a folder's cameras (MODEL.ply)")
    cams.add_argument("--cameras", default=None, help="folder with sparse/0 (and images/ for the names)")
    cams.add_argument("--out", default=None, help="output folder")
    cams.add_argument("--which", default="all", choices=["all", "reference", "inference"])
    cams.add_argument("--downscale", type=float, default=1.0)
    cams.add_argument("--reference", default=None,
                      help="3DGS_ref PLY whose alpha filters the change masks, as the paper's (RUN/reference_3dgs.ply "
                           "of a detect run); without it the change model's own alpha is used")
    cams.add_argument("--no-alpha", action="store_true", help="do not filter the change masks by alpha >= 0.5")
    p.add_argument("--backend", default="auto", choices=["auto", "torch", "numba"])
    p.set_defaults(func=handler)
