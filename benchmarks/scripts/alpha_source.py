"""Which alpha the final filter should use: 3DGS_ref's (the paper's A_ren) or the change model's own.

    python benchmarks/scripts/alpha_source.py RUNS datasets/synth-paslcd OUT.md

For every ``RUNS/<Scene>/<Instance>`` of a ``splatkit bench suite`` output, the final model
(``cache/augmented.ply``) is rendered at the inference poses and scored (mIoU) three ways: change >= 0.5
alone, with the change model's alpha >= 0.5, and with 3DGS_ref's (``cache/reference.ply``) alpha >= 0.5.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
from _results import inference_miou, instance_at_width, suite_runs, write_result

from splatkit.change import render_views
from splatkit.gaussians import Gaussians
from splatkit.metrics import to_markdown


def scores(run: Path, instance_dir: Path) -> dict[str, float]:
    final = Gaussians.load_ply(run / "cache" / "augmented.ply")
    reference = Gaussians.load_ply(run / "cache" / "reference.ply")
    probe = np.load(run / "cache" / "inference_masks.npz")["combined"]
    instance = instance_at_width(instance_dir, probe.shape[2])
    cams = [v.camera for v in instance.inference]
    _, own_alpha, change = render_views(final, cams, change=True)
    _, ref_alpha, _ = render_views(reference, cams)
    filters = {"no filter": 1, "change-model alpha": own_alpha >= 0.5, "reference alpha": ref_alpha >= 0.5}
    return {label: inference_miou((change >= 0.5) & keep, instance) for label, keep in filters.items()}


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
