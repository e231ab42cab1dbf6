"""What the benchmark scripts that read a finished ``splatkit bench suite`` output share."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from splatkit.datasets.paslcd import Instance, load_instance
from splatkit.masks import THRESHOLD, CandidateMasks
from splatkit.metrics import evaluate_masks, summarize, to_markdown


def suite_runs(runs: Path, marker: str) -> list[Path]:
    """The run folders ``runs/<Scene>/<Instance>`` that hold ``marker`` (a path inside a run), sorted."""
    depth = len(Path(marker).parts)
    return [path.parents[depth - 1] for path in sorted(Path(runs).glob(f"*/*/{marker}"))]


def write_result(out: Path, script: str, argv: Sequence[str], body: str) -> str:
    """Write ``out``: the exact command (``python benchmarks/scripts/<script> <argv>``), then ``body``."""
    text = f"```\npython benchmarks/scripts/{script} {' '.join(argv)}\n```\n\n{body}\n"
    Path(out).write_text(text)
    return text


def instance_at_width(instance_dir: Path, width: int) -> Instance:
    """The instance loaded at the image width (pixels) a run trained at."""
    full_width = json.loads((Path(instance_dir) / "scene.json").read_text())["size"][0]
    return load_instance(instance_dir, downscale=full_width / width)


def cached_inference(run: Path, instance_dir: Path) -> tuple[np.ndarray, np.ndarray, Instance]:
    """3DGS_ref's cached renders at the inference poses, the inference photos, and the instance.

    Returns
    -------
    rendered, real : np.ndarray
        (B, H, W, 3) float32 in [0, 1], at the run's resolution.
    instance : Instance
        Loaded at that resolution.
    """
    rendered = np.load(Path(run) / "cache" / "rendered_inference.npy").astype(np.float32)
    instance = instance_at_width(instance_dir, rendered.shape[2])
    real = np.stack([v.image() for v in instance.inference]).astype(np.float32)
    return rendered, real, instance


def changed_pixels(instance: Instance) -> np.ndarray:
    """(B, H, W) bool: the pixels the inference views' ground truth calls changed."""
    return np.stack([v.gt_mask() for v in instance.inference]) >= THRESHOLD


def psnr(a: np.ndarray, b: np.ndarray, where: np.ndarray | None = None) -> float:
    """PSNR (dB) of images in [0, 1], over the pixels ``where`` ((B, H, W) bool) is true, or all."""
    squared_error = (np.asarray(a) - np.asarray(b)) ** 2
    return float(-10 * np.log10((squared_error if where is None else squared_error[where]).mean()))


def inference_miou(masks: np.ndarray, instance: Instance) -> float:
    """Mean IoU of (B, H, W) masks (>= 0.5 is change) against the inference views' ground truth."""
    names = [v.name for v in instance.inference]
    gts = {v.name: v.gt_mask() for v in instance.inference}
    return summarize(evaluate_masks(dict(zip(names, np.asarray(masks, np.float32))), gts))["miou"]


def baseline_and_fs_miou(masks: CandidateMasks, instance: Instance, label: str) -> dict[str, float]:
    """``{"FD <label>": ..., "F&S <label>": ...}``: per-view Feature Diff and F&S (M_FS >= 0.5) mIoU."""
    return {f"FD {label}": inference_miou(masks.feature_diff, instance),
            f"F&S {label}": inference_miou(masks.combined >= THRESHOLD, instance)}


def variant_table_main(
    argv: Sequence[str], doc: str, script: str, marker: str, scores: Callable[[Path, Path], dict[str, float]],
    value: str = "mIoU",
) -> int:
    """``main`` of a script that scores variants per instance: ``RUNS SUITE OUT.md`` in ``argv``.

    ``scores(run, instance_dir)`` gives one instance's ``{variant: score}`` (``value`` names the
    score); the means over the instances and the per-instance table go to ``OUT.md`` behind the
    exact command.
    """
    if len(argv) != 3:
        print(doc)
        return 2
    runs, suite, out = map(Path, argv)
    rows = []
    for run in suite_runs(runs, marker):
        row = {"scene": run.parent.name, "instance": run.name, **scores(run, suite / run.parent.name / run.name)}
        print(row, flush=True)
        rows.append(row)
    df = pd.DataFrame(rows)
    mean = df.drop(columns=["scene", "instance"]).mean()
    summary = pd.DataFrame({"variant": mean.index, f"mean {value}": mean.to_numpy()}).round(4)
    write_result(out, script, argv,
                 f"Per-view {value} over the {len(df)} instances (no training: 3DGS_ref's cached renders at the "
                 f"inference poses).\n\n{to_markdown(summary)}\n\n## Per instance\n\n{to_markdown(df.round(3))}")
    print(to_markdown(summary))
    return 0
