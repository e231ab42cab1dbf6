"""Where lifting the candidate masks into Change-3DGS wins and loses pixels, over a suite benchmark's runs.

    python benchmarks/scripts/lifting_breakdown.py runs/suite_ds2 datasets/synth-paslcd \
        benchmarks/results/lifting_breakdown.md

For every ``RUNS/<Scene>/<Instance>`` (a ``splatkit bench suite`` output) the per-view candidate mask M_FS
(``cache/inference_masks.npz``, >= 0.5) is compared pixel by pixel with the final multi-view mask
(``masks/binary``) against the ground truth: changed pixels the candidates found and lifting kept or lost,
changed pixels lifting recovered, and false positives lifting removed, kept or added. Fractions of the
changed (ground-truth) pixels and of the candidates' false positives, summed over all views.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
from _results import suite_runs, write_result
from PIL import Image

from splatkit.metrics import to_markdown


def counts(run: Path, instance: Path) -> dict[str, int]:
    masks = np.load(run / "cache" / "inference_masks.npz")["combined"] >= 0.5
    names = sorted(p.name for p in (run / "masks" / "binary").iterdir())
    c = dict.fromkeys(("gt", "kept", "lost", "recovered", "missed", "fp_candidates", "fp_removed", "fp_added"), 0)
    for cand, name in zip(masks, names):
        final = np.asarray(Image.open(run / "masks" / "binary" / name)) > 127
        gt_img = Image.open(instance / "gt_mask" / name).convert("L").resize(final.shape[::-1], Image.NEAREST)
        gt = np.asarray(gt_img) > 127
        c["gt"] += int(gt.sum())
        c["kept"] += int((gt & cand & final).sum())
        c["lost"] += int((gt & cand & ~final).sum())
        c["recovered"] += int((gt & ~cand & final).sum())
        c["missed"] += int((gt & ~cand & ~final).sum())
        c["fp_candidates"] += int((~gt & cand).sum())
        c["fp_removed"] += int((~gt & cand & ~final).sum())
        c["fp_added"] += int((~gt & ~cand & final).sum())
    return c


def row(name: str, c: dict[str, int]) -> dict:
    g, f = max(c["gt"], 1), max(c["fp_candidates"], 1)
    return {"instance": name, "candidate recall": (c["kept"] + c["lost"]) / g,
            "final recall": (c["kept"] + c["recovered"]) / g,
            "lost by lifting": c["lost"] / g, "recovered by lifting": c["recovered"] / g,
            "candidate FP removed": c["fp_removed"] / f, "FP added (of candidate FP)": c["fp_added"] / f}


def main(argv: list[str]) -> int:
    runs, suite, out = (Path(a) for a in argv)
    rows, total = [], {}
    for run in suite_runs(runs, "metrics.json"):
        c = counts(run, suite / run.parent.name / run.name)
        rows.append(row(f"{run.parent.name}/{run.name}", c))
        total = {k: total.get(k, 0) + v for k, v in c.items()}
    rows.append(row("**all (pixels summed)**", total))
    table = pd.DataFrame(rows)
    text = write_result(out, Path(__file__).name, argv,
                        "Candidate = per-view M_FS >= 0.5, final = Change-3DGS +aug +alpha binary mask. Recall "
                        "columns are fractions of the ground-truth changed pixels; FP columns fractions of the "
                        "candidates' false-positive pixels.\n\n" + to_markdown(table.round(3)))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
