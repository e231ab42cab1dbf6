"""How selective each per-view candidate mask is, and how well 3DGS_ref renders the unchanged pixels.

    python benchmarks/scripts/candidate_precision.py RUNS datasets/synth-paslcd OUT.md

For every ``RUNS/<Scene>/<Instance>`` of a ``splatkit bench suite`` output, from the cached candidate
masks (``cache/inference_masks.npz``) and the cached render of 3DGS_ref at the inference poses:

- PSNR (dB) of the render against the inference photo over the pixels the ground truth calls
  unchanged: what a structure-aware mask has to work with;
- for M_S, M_F and M_FS (each >= 0.5): the fraction of unchanged pixels marked (false-positive
  rate) and of changed pixels marked (recall).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
from _results import cached_inference, changed_pixels, psnr, suite_runs, write_result

from splatkit.masks import THRESHOLD
from splatkit.metrics import to_markdown


def stats(run: Path, instance_dir: Path) -> dict[str, float]:
    rendered, real, instance = cached_inference(run, instance_dir)
    masks = np.load(run / "cache" / "inference_masks.npz")
    changed = changed_pixels(instance)
    unchanged = ~changed
    out = {"PSNR unchanged (dB)": psnr(rendered, real, unchanged)}
    for label, key in (("M_S", "structure"), ("M_F", "feature"), ("M_FS", "combined")):
        marked = masks[key] >= THRESHOLD
        out[f"{label} FP rate"] = float(marked[unchanged].mean())
        out[f"{label} recall"] = float(marked[changed].mean()) if changed.any() else float("nan")
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 3:
        print(__doc__)
        return 2
    runs, suite, out = map(Path, argv)
    rows = [{"instance": f"{run.parent.name}/{run.name}", **stats(run, suite / run.parent.name / run.name)}
            for run in suite_runs(runs, "cache/inference_masks.npz")]
    df = pd.DataFrame(rows)
    mean = {"instance": "**mean over instances**", **df.drop(columns=["instance"]).mean().to_dict()}
    df = pd.concat([df, pd.DataFrame([mean])], ignore_index=True).round(3)
    text = write_result(out, Path(__file__).name, argv,
                        "Per-view candidate masks (>= 0.5) against the ground truth, and 3DGS_ref's render "
                        "quality at the inference poses over the unchanged pixels.\n\n" + to_markdown(df))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
