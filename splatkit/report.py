"""What a change-detection run writes: masks, candidates, renders, the model, metrics and figures.

Layout of ``RUN/``::

    masks/binary/<stem>.png        final masks (0/255)
    masks/continuous/<stem>.png    rendered change map (8-bit)
    candidates/{feature,structure,combined,feature_diff}/<stem>.png
    renders/reference/<stem>.png   3DGS_ref at the inference poses
    grid/<stem>.png                inference | rendered ref | M_S | M_F | M_FS | ours | gt
    change_3dgs.ply                the change-aware model (standard 3DGS layout + change attributes)
    reference_3dgs.ply             3DGS_ref (its alpha is the alpha filter's, see render_masks)
    metrics.json, metrics.csv, metrics.md   when ground truth exists
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from splatkit.change import DetectConfig, PipelineResult, render_masks
from splatkit.datasets.images import save_image, save_mask
from splatkit.datasets.paslcd import Instance
from splatkit.eval import THRESHOLD, evaluate_masks, summarize, to_markdown
from splatkit.io import write_json_atomic

GRID_COLUMNS = ("inference", "rendered ref", "M_S", "M_F", "M_FS", "ours", "gt")


def method_predictions(result: PipelineResult, instance: Instance, config: DetectConfig) -> dict[str, np.ndarray]:
    """Binary (B, H, W) predictions of every method a run can score, keyed by the paper's row names."""
    cams = [v.camera for v in instance.inference]
    preds = {
        "Feature Diff": result.inf_masks.feature_diff,
        "Per-view F&S": (result.inf_masks.combined >= THRESHOLD).astype(np.float32),
        "Change-3DGS": render_masks(result.g_change, cams, alpha_filter=False, backend=config.backend,
                                     device=config.device).binary,
    }
    if result.ref_masks is not None:
        preds["Change-3DGS +aug"] = render_masks(result.g_final, cams, alpha_filter=False,
                                                 backend=config.backend, device=config.device).binary
    label = "Change-3DGS +aug +alpha" if result.ref_masks is not None else "Change-3DGS +alpha"
    if config.alpha_filter:
        preds[label] = result.maps.binary
    return preds


def evaluate_run(result: PipelineResult, instance: Instance, config: DetectConfig) -> pd.DataFrame | None:
    """One row per method: mIoU, mF1, mean FP / FN pixels (None without ground truth)."""
    all_gts = {v.name: v.gt_mask() for v in instance.inference}
    gts = {k: g for k, g in all_gts.items() if g is not None}
    if not gts:
        return None
    names = [v.name for v in instance.inference]
    rows = []
    for method, pred in method_predictions(result, instance, config).items():
        per_image = evaluate_masks({n: p for n, p in zip(names, pred) if n in gts}, gts)
        rows.append({"method": method, **summarize(per_image)})
    return pd.DataFrame(rows)


def render_quality(result: PipelineResult, instance: Instance, config: DetectConfig) -> dict[str, float]:
    """PSNR (dB) of 3DGS_ref on the reference views and of Change-3DGS on the inference views."""
    from splatkit.change import train_views
    from splatkit.train import evaluate, resolve_device

    device = resolve_device(config.device)
    return {
        "reference_3dgs_on_reference_views": evaluate(result.g_ref.to(device), train_views(instance.reference),
                                                      backend=config.backend)["psnr"],
        "change_3dgs_on_inference_views": evaluate(result.g_final.to(device), train_views(instance.inference),
                                                   backend=config.backend)["psnr"],
    }


def _gray(mask: np.ndarray) -> np.ndarray:
    return np.repeat(np.clip(mask, 0, 1)[..., None], 3, axis=-1)


def qualitative_row(images: list[np.ndarray], gap: int = 2) -> np.ndarray:
    """Images (H, W, 3) or masks (H, W) side by side with white gaps: (H, n W + gaps, 3)."""
    tiles = [img if img.ndim == 3 else _gray(img) for img in images]
    h = tiles[0].shape[0]
    spacer = np.ones((h, gap, 3), np.float32)
    out = [tiles[0]]
    for t in tiles[1:]:
        out += [spacer, t]
    return np.concatenate(out, axis=1)


def write_outputs(result: PipelineResult, instance: Instance, run_dir: str | os.PathLike,
                  config: DetectConfig) -> dict:
    """Write masks, candidates, renders, grids, the model and metrics; returns the summary dict."""
    run = Path(run_dir)
    stems = [Path(v.name).stem for v in instance.inference]
    m = result.inf_masks
    for i, (stem, view) in enumerate(zip(stems, instance.inference)):
        save_mask(run / "masks" / "binary" / f"{stem}.png", result.maps.binary[i] >= THRESHOLD)
        save_image(run / "masks" / "continuous" / f"{stem}.png", _gray(result.maps.change[i]))
        for kind in ("feature", "structure", "combined", "feature_diff"):
            save_image(run / "candidates" / kind / f"{stem}.png", _gray(getattr(m, kind)[i]))
        save_image(run / "renders" / "reference" / f"{stem}.png", result.rendered[i])
        gt = view.gt_mask()
        gt_tile = np.zeros_like(m.combined[i]) if gt is None else gt.astype(np.float32)
        row = [view.image(), result.rendered[i], m.structure[i], m.feature[i], m.combined[i],
               result.maps.binary[i], gt_tile]
        save_image(run / "grid" / f"{stem}.png", qualitative_row(row))
    result.g_final.save_ply(run / "change_3dgs.ply")
    result.g_ref.save_ply(run / "reference_3dgs.ply")  # its alpha filters masks at new poses (splatkit render)

    summary = {
        "instance": instance.name,
        "instance_dir": str(instance.root),
        "n_reference": len(instance.reference),
        "n_inference": len(instance.inference),
        "n_gaussians": len(result.g_final),
        "stage_seconds": {k: round(v, 2) for k, v in result.stage_seconds.items()},
        "empty_candidate_views": int(m.is_empty(config.masks if len(config.masks) <= 2 else "fs").sum()),
        "config": config.resolved(instance).to_dict(),
    }
    summary["psnr"] = render_quality(result, instance, config)
    table = evaluate_run(result, instance, config)
    if table is not None:
        summary["methods"] = table.to_dict(orient="records")
        table.to_csv(run / "metrics.csv", index=False)
        (run / "metrics.md").write_text(to_markdown(table) + "\n")
    write_json_atomic(run / "metrics.json", summary)
    return summary
