"""``splatkit export RUN_OR_PLY --format ...``: change-aware model exports for 3D viewers.

Reads RUN/change_3dgs.ply (the model `splatkit detect` writes) or a 3DGS PLY given directly, and
writes one of:

  splat          standard 3DGS PLY, change attributes kept            -> <stem>_splat.ply
  heatmap-splat  3DGS PLY coloured by a colour map of the change value -> <stem>_heatmap.ply
                 (changed Gaussians, c >= --threshold, take the change opacity; the others keep
                 --dim times their opacity, as a dark translucent context)
  pointcloud     Open3D point cloud of the centres coloured by change  -> <stem>_points.ply
                 (all Gaussians, or those with c >= --threshold when given)
  instances      changed Gaussians (c >= --threshold, change opacity >= --min-change-opacity)
                 clustered with DBSCAN into change instances with oriented boxes
                                                 -> <stem>_instances.json + <stem>_instances_boxes.ply
                 with --truth SCENE_JSON, also precision / recall of the boxes vs the true
                 changed objects at 3D IoU >= --iou

Outputs go to RUN/exports/ (or exports/ beside the PLY) unless --out names the file (for
instances, the JSON; the line set goes beside it as <name>_boxes.ply).

examples:
  splatkit export runs/cantina1 --format heatmap-splat
  splatkit export runs/cantina1 --format pointcloud --threshold 0.5 --cmap viridis --out cantina_changed.ply
  splatkit export runs/cantina1 --format instances --truth datasets/synth-paslcd/Cantina/Instance_1
"""

from __future__ import annotations

import argparse
from pathlib import Path

FORMATS = ("splat", "heatmap-splat", "pointcloud", "instances")
_SUFFIX = {"splat": "_splat.ply", "heatmap-splat": "_heatmap.ply", "pointcloud": "_points.ply",
           "instances": "_instances.json"}


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "export",
        help="export a change-aware model for 3D viewers (3DGS PLY, heatmap splat, point cloud, change "
        "instances)",
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("source", metavar="RUN_OR_PLY", type=Path,
                        help="run folder of `splatkit detect` (reads change_3dgs.ply) or a 3DGS PLY file")
    parser.add_argument("--format", required=True, choices=FORMATS, help="what to write")
    parser.add_argument("--out", type=Path, default=None, help="output file (default: see above)")
    parser.add_argument("--cmap", default="inferno",
                        help="matplotlib colour map of the change value (default: %(default)s)")
    parser.add_argument("--threshold", type=float, default=None,
                        help="change value at which a Gaussian counts as changed (default: 0.5; for "
                        "pointcloud, no filtering)")
    parser.add_argument("--dim", type=float, default=None,
                        help="heatmap-splat: opacity factor of unchanged Gaussians (default: 0.25)")
    parser.add_argument("--min-change-opacity", type=float, default=0.1,
                        help="instances: minimum change opacity of a changed Gaussian (default: %(default)s)")
    parser.add_argument("--eps", type=float, default=None,
                        help="instances: DBSCAN radius in world units (default: 5 x the median "
                        "nearest-neighbour spacing of the changed Gaussians)")
    parser.add_argument("--min-points", type=int, default=10,
                        help="instances: DBSCAN minimum cluster size (default: %(default)s)")
    parser.add_argument("--truth", type=Path, default=None,
                        help="instances: scene.json (or its instance folder) of a synthetic instance to "
                        "score against")
    parser.add_argument("--iou", type=float, default=0.25,
                        help="instances: 3D IoU at which a box matches a true box (default: %(default)s)")
    parser.set_defaults(func=handler)
    return parser


def resolve_model(source: Path) -> Path:
    """The PLY of ``source``: ``source/change_3dgs.ply`` for a run folder, else ``source`` itself."""
    source = Path(source)
    if source.is_dir():
        ply = source / "change_3dgs.ply"
        if not ply.is_file():
            raise FileNotFoundError(f"{source}: run folder without change_3dgs.ply (run `splatkit detect "
                                    f"INSTANCE --out {source}` first, or pass a PLY file)")
        return ply
    if not source.is_file():
        raise FileNotFoundError(f"{source}: no such run folder or PLY file")
    return source


def default_output(source: Path, ply: Path, fmt: str) -> Path:
    """``<RUN>/exports/<stem><suffix>`` for a run folder, ``<ply dir>/exports/<stem><suffix>`` for a file."""
    folder = (Path(source) if Path(source).is_dir() else ply.parent) / "exports"
    return folder / f"{ply.stem}{_SUFFIX[fmt]}"


def _export_instances(g, ply: Path, out: Path, args) -> list[Path]:
    from splatkit.change_instances import (
        change_instances,
        changed_mask,
        default_eps,
        match_instances,
        true_change_boxes,
    )
    from splatkit.export import export_instances

    threshold = 0.5 if args.threshold is None else args.threshold
    eps = args.eps
    if eps is None:  # resolved here so the JSON records the radius used
        eps = default_eps(g.means.detach().cpu().numpy()[changed_mask(g, threshold, args.min_change_opacity)])
    instances = change_instances(g, threshold=threshold, min_change_opacity=args.min_change_opacity,
                                 eps=eps, min_points=args.min_points)
    meta = {"source": str(ply), "threshold": threshold, "min_change_opacity": args.min_change_opacity,
            "eps": eps, "min_points": args.min_points}
    print(f"{len(instances)} change instance(s)")
    for inst in instances:
        print(f"  #{inst.id}: {inst.n_gaussians} Gaussians, mean change {inst.mean_change:.3f}, "
              f"centroid {inst.centroid.round(3).tolist()}, box {inst.obb_extent.round(3).tolist()} "
              f"(volume {inst.volume:.4g})")
    if args.truth is not None:
        scores = match_instances(instances, true_change_boxes(args.truth), iou_threshold=args.iou)
        meta["truth"] = {"source": str(args.truth), **scores}
        print(f"vs {scores['n_true']} true box(es) at 3D IoU >= {args.iou}: "
              f"precision {scores['precision']:.3f}, recall {scores['recall']:.3f}, F1 {scores['f1']:.3f}")
    boxes = out.with_name(f"{out.stem}_boxes.ply")
    export_instances(instances, out, boxes, meta=meta)
    return [out, boxes]


def handler(args) -> int:
    from splatkit.export import HEATMAP_DIM, export_heatmap_splat, export_pointcloud, export_splat
    from splatkit.gaussians import Gaussians

    ply = resolve_model(args.source)
    out = args.out or default_output(args.source, ply, args.format)
    if out.resolve() == ply.resolve():
        raise ValueError(f"--out {out} would overwrite the model being exported; choose another path")
    want = ".json" if args.format == "instances" else ".ply"
    if out.suffix.lower() != want:
        raise ValueError(f"--out {out}: {args.format} is written as {want[1:].upper()}; use a {want} name")
    g = Gaussians.load_ply(ply)
    if args.format == "splat":
        written = [export_splat(g, out)]
    elif args.format == "heatmap-splat":
        dim = HEATMAP_DIM if args.dim is None else args.dim
        written = [export_heatmap_splat(g, out, cmap=args.cmap, threshold=0.5 if args.threshold is None
                                        else args.threshold, dim=dim)]
    elif args.format == "pointcloud":
        written = [export_pointcloud(g, out, cmap=args.cmap, threshold=args.threshold)]
    else:
        written = _export_instances(g, ply, out, args)
    for path in written:
        print(f"wrote {path}")
    return 0
