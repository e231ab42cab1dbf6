"""Pixel recall of the candidate and final masks per change type (add, remove, move, decal, ...).

    python benchmarks/scripts/recall_by_change_type.py RUNS datasets/synth-paslcd OUT.md [RUNS2 ...]

For every ``RUNS/<Scene>/<Instance>`` of a ``splatkit bench suite`` output (its downscale: the synthetic
image width in ``scene.json`` over the width of its masks), each ground-truth changed pixel of an
inference view is attributed to the change whose 3D box (``scene.json``: ``box_pre`` / ``box_post``,
both for a move) projects over it; pixels under no box or under several are left out. Recall =
attributed pixels the mask marks / attributed pixels, summed over views and instances, for the
per-view candidates (M_FS >= 0.5, ``cache/inference_masks.npz``) and the final mask
(``masks/binary``). Several run roots give one final-recall column each.
"""

from __future__ import annotations

import itertools
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd
from _results import instance_at_width, suite_runs, write_result

from splatkit.masks import read_mask
from splatkit.metrics import to_markdown


def box_rect(box, camera, shape) -> np.ndarray:
    """(H, W) bool: the bounding rectangle of a 3D box's projected corners (empty if behind the camera)."""
    h, w = shape
    rect = np.zeros(shape, bool)
    uv, z = camera.project(np.array(list(itertools.product(*zip(*box)))))
    if (z <= 0).any():
        return rect
    u0, v0 = np.clip(np.floor(uv.min(0)).astype(int), 0, [w, h])
    u1, v1 = np.clip(np.ceil(uv.max(0)).astype(int), 0, [w, h])
    rect[v0:v1, u0:u1] = True
    return rect


def counts(run: Path, instance_dir: Path) -> dict[str, np.ndarray]:
    """Per change type: [attributed gt pixels, marked by the candidates, marked by the final mask]."""
    scene = json.loads((instance_dir / "scene.json").read_text())
    candidates = np.load(run / "cache" / "inference_masks.npz")["combined"] >= 0.5
    instance = instance_at_width(instance_dir, candidates.shape[2])
    changes = scene["changes"]
    out: dict[str, np.ndarray] = defaultdict(lambda: np.zeros(3, np.int64))
    for view, candidate in zip(instance.inference, candidates):
        gt = view.gt_mask() >= 0.5
        final = read_mask(run / "masks" / "binary" / f"{Path(view.name).stem}.png") >= 0.5
        rects = [np.any([box_rect(b, view.camera, gt.shape) for b in (c["box_pre"], c["box_post"]) if b], axis=0)
                 for c in changes]
        owners = np.sum(rects, axis=0)
        for change, rect in zip(changes, rects):
            pixels = gt & rect & (owners == 1)
            out[change["type"]] += [pixels.sum(), (pixels & candidate).sum(), (pixels & final).sum()]
    return out


def table(roots: list[Path], suite: Path) -> pd.DataFrame:
    totals: dict[str, dict[str, np.ndarray]] = {}
    for root in roots:
        acc: dict[str, np.ndarray] = defaultdict(lambda: np.zeros(3, np.int64))
        for run in suite_runs(root, "metrics.json"):
            for kind, c in counts(run, suite / run.parent.name / run.name).items():
                acc[kind] += c
        totals[str(root)] = acc
    first = totals[str(roots[0])]
    rows = []
    for kind in sorted(first):
        n, cand, _ = first[kind]
        row = {"change type": kind, "gt pixels": int(n), "candidate recall": round(cand / max(n, 1), 3)}
        for root in roots:
            row[f"final recall ({root.name})"] = round(totals[str(root)][kind][2] / max(n, 1), 3)
        rows.append(row)
    return pd.DataFrame(rows)


def main(argv: list[str]) -> int:
    if len(argv) < 3:
        print(__doc__)
        return 2
    roots, suite, out = [Path(argv[0]), *map(Path, argv[3:])], Path(argv[1]), Path(argv[2])
    df = table(roots, suite)
    write_result(out, Path(__file__).name, argv, to_markdown(df))
    print(to_markdown(df))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
