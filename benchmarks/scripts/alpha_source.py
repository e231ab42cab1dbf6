"""Which alpha the final filter should use: 3DGS_ref's (the paper's A_ren) or the change model's own.

    python benchmarks/scripts/alpha_source.py RUNS datasets/synth-paslcd OUT.md

For every ``RUNS/<Scene>/<Instance>`` of a ``splatkit bench suite`` output, the final model
(``cache/augmented.ply``) is rendered at the inference poses and scored (mIoU) three ways: change >= 0.5
alone, with the change model's alpha >= 0.5, and with 3DGS_ref's (``cache/reference.ply``) alpha >= 0.5.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from _results import suite_runs, write_result

from splatkit.change import render_views
from splatkit.datasets.paslcd import load_instance
from splatkit.gaussians import Gaussians
from splatkit.metrics import evaluate_masks, summarize, to_markdown


def scores(run: Path, instance_dir: Path) -> dict[str, float]:
    width = json.loads((instance_dir / "scene.json").read_text())["size"][0]
    final = Gaussians.load_ply(run / "cache" / "augmented.ply")
    reference = Gaussians.load_ply(run / "cache" / "reference.ply")
    probe = np.load(run / "cache" / "inference_masks.npz")["combined"]
    instance = load_instance(instance_dir, downscale=width / probe.shape[2])
    cams = [v.camera for v in instance.inference]
    _, own_alpha, change = render_views(final, cams, change=True)
    _, ref_alpha, _ = render_views(reference, cams)
    gts = {v.name: v.gt_mask() for v in instance.inference}
    names = [v.name for v in instance.inference]
    out = {}
    filters = {"no filter": 1, "change-model alpha": own_alpha >= 0.5, "reference alpha": ref_alpha >= 0.5}
    for label, keep in filters.items():
        pred = ((change >= 0.5) & keep).astype(np.float32)
        out[label] = summarize(evaluate_masks(dict(zip(names, pred)), gts))["miou"]
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 3:
        print(__doc__)
        return 2
    runs, suite, out = map(Path, argv)
    rows = []
    for run in suite_runs(runs, "cache/augmented.ply"):
        rows.append({"scene": run.parent.name, "instance": run.name, **scores(run, suite / run.parent.name / run.name)})
    df = pd.DataFrame(rows)
    mean = {"scene": "Average", "instance": "all", **df.drop(columns=["scene", "instance"]).mean().to_dict()}
    df = pd.concat([df, pd.DataFrame([mean])], ignore_index=True).round(4)
    write_result(out, Path(__file__).name, argv,
                 f"mIoU of Change-3DGS +aug at the inference poses.\n\n{to_markdown(df)}")
    print(to_markdown(df))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
