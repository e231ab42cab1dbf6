"""Change-localisation metrics: per-image IoU / F1 of the change class, pixel AUROC, tables.

Protocol (paper Sec. 4.2): every prediction is binarised at 0.5 (``pred >= 0.5`` is change; no
tuned thresholds, since there are no labels), IoU and F1 are computed for the *change* class of
each image, and mIoU / mF1 are means over images (not pooled over pixels).

Empty-mask conventions (``tp``, ``fp``, ``fn`` are pixel counts of one image):

=====================  =====================  =====  =====
ground truth           prediction             IoU    F1
=====================  =====================  =====  =====
empty                  empty                  1      1      nothing to find, nothing claimed
empty                  non-empty              0      0      every claimed pixel is false
non-empty              empty                  0      0      every change pixel missed
non-empty              non-empty              tp / (tp + fp + fn), 2 tp / (2 tp + fp + fn)
=====================  =====================  =====  =====

The non-degenerate formulas already give 0 in rows 2 and 3; only row 1 (0/0) needs a rule, and a
perfect answer scores 1. AUROC needs both classes in the ground truth; otherwise it is NaN
(undefined) and is skipped by the means in :func:`summarize`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from splatkit.io import write_text_atomic

#: The one threshold of the method and its evaluation: candidate masks, the change and alpha cuts of the
#: final mask, and the binarisation of predictions and ground truth (the midpoint of [0, 1]; there are no
#: labels to tune it on).
THRESHOLD = 0.5


def binarize(mask: np.ndarray, threshold: float = THRESHOLD) -> np.ndarray:
    """Boolean change mask: ``mask >= threshold`` (bool input is returned as is)."""
    mask = np.asarray(mask)
    return mask if mask.dtype == bool else mask >= threshold


def _pair(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, g = binarize(pred), binarize(gt)
    if p.shape != g.shape:
        raise ValueError(f"prediction shape {p.shape} differs from ground-truth shape {g.shape}")
    return p, g


def confusion(pred: np.ndarray, gt: np.ndarray) -> dict[str, int]:
    """Pixel counts of the change class.

    Parameters
    ----------
    pred, gt : np.ndarray
        (H, W) masks, binary or continuous (binarised at >= 0.5).

    Returns
    -------
    dict
        ``tp``, ``fp``, ``fn``, ``tn`` as ints.
    """
    p, g = _pair(pred, gt)
    tp = int(np.count_nonzero(p & g))
    fp = int(np.count_nonzero(p & ~g))
    fn = int(np.count_nonzero(~p & g))
    return {"tp": tp, "fp": fp, "fn": fn, "tn": int(p.size) - tp - fp - fn}


def _iou(c: Mapping[str, int]) -> float:
    union = c["tp"] + c["fp"] + c["fn"]
    return 1.0 if union == 0 else c["tp"] / union


def _f1(c: Mapping[str, int]) -> float:
    denom = 2 * c["tp"] + c["fp"] + c["fn"]
    return 1.0 if denom == 0 else 2 * c["tp"] / denom


def change_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """IoU of the change class of one image (1 when both masks are empty; see module docs)."""
    return _iou(confusion(pred, gt))


def change_f1(pred: np.ndarray, gt: np.ndarray) -> float:
    """F1 (Dice) of the change class of one image (1 when both masks are empty)."""
    return _f1(confusion(pred, gt))


def _average_ranks(values: np.ndarray) -> np.ndarray:
    """1-based ranks of ``values``, ties sharing the mean of the ranks they span."""
    _, inverse, counts = np.unique(values, return_inverse=True, return_counts=True)
    last = np.cumsum(counts)  # rank of the last member of each group of equal values
    return (last - (counts - 1) / 2.0)[inverse.ravel()]


def pixel_auroc(scores: np.ndarray, gt: np.ndarray) -> float:
    """Area under the ROC curve of per-pixel change scores.

    Computed exactly as the Mann-Whitney U statistic: the probability that a random change pixel
    scores higher than a random unchanged one, ties counting one half.

    Parameters
    ----------
    scores : np.ndarray
        Continuous change scores, any shape.
    gt : np.ndarray
        Ground truth of the same shape (binarised at >= 0.5).

    Returns
    -------
    float
        In [0, 1]; NaN when the ground truth has a single class.
    """
    s = np.asarray(scores, dtype=np.float64).ravel()
    g = binarize(gt).ravel()
    if s.shape != g.shape:
        raise ValueError(f"scores have {s.size} values, ground truth {g.size}")
    n_pos = int(np.count_nonzero(g))
    n_neg = g.size - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    rank_sum = float(_average_ranks(s)[g].sum())
    return (rank_sum - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg)


def pooled_auroc(preds: Mapping[str, np.ndarray], gts: Mapping[str, np.ndarray]) -> float:
    """Pixel AUROC over all pixels of all images together (the MAD benchmark's pixel AUROC)."""
    names = sorted(gts)
    return pixel_auroc(
        np.concatenate([np.ravel(preds[n]) for n in names]), np.concatenate([np.ravel(gts[n]) for n in names])
    )


def is_continuous(mask: np.ndarray) -> bool:
    """Whether a map holds values other than 0 and 1 (then AUROC is informative)."""
    mask = np.asarray(mask)
    return mask.dtype != bool and bool(np.any((mask != 0) & (mask != 1)))


def evaluate_masks(preds: Mapping[str, np.ndarray], gts: Mapping[str, np.ndarray]) -> pd.DataFrame:
    """Per-image metrics.

    Parameters
    ----------
    preds : mapping of str to np.ndarray
        Image name -> (H, W) prediction, binary or continuous in [0, 1].
    gts : mapping of str to np.ndarray
        Image name -> (H, W) ground-truth mask; every name needs a prediction.

    Returns
    -------
    pandas.DataFrame
        One row per ground-truth image, sorted by name: ``name``, ``iou``, ``f1``, ``tp``, ``fp``,
        ``fn`` (pixels), plus ``auroc`` when any prediction is continuous.

    Raises
    ------
    ValueError
        Predictions missing for some ground-truth names (listed), or shapes differ.
    """
    missing = sorted(set(gts) - set(preds))
    if missing:
        raise ValueError(f"no prediction for {len(missing)} ground-truth image(s): {', '.join(missing)}")
    with_auroc = any(is_continuous(preds[n]) for n in gts)
    rows = []
    for name in sorted(gts):
        c = confusion(preds[name], gts[name])
        row = {"name": name, "iou": _iou(c), "f1": _f1(c), "tp": c["tp"], "fp": c["fp"], "fn": c["fn"]}
        if with_auroc:
            row["auroc"] = pixel_auroc(preds[name], gts[name])
        rows.append(row)
    columns = ["name", "iou", "f1", "tp", "fp", "fn"] + (["auroc"] if with_auroc else [])
    return pd.DataFrame(rows, columns=columns)


def summarize(per_image: pd.DataFrame) -> dict[str, float | int]:
    """Averages over images of a :func:`evaluate_masks` table.

    Returns
    -------
    dict
        ``n_images``, ``miou``, ``mf1``, ``mean_fp`` and ``mean_fn`` (pixels per image), and
        ``mean_auroc`` (over images where it is defined) when the table has an ``auroc`` column.
        Means of an empty table are NaN.
    """
    out: dict[str, float | int] = {"n_images": int(len(per_image))}
    for key, col in (("miou", "iou"), ("mf1", "f1"), ("mean_fp", "fp"), ("mean_fn", "fn")):
        out[key] = float(per_image[col].mean()) if len(per_image) else float("nan")
    if "auroc" in per_image:
        valid = per_image["auroc"].dropna()
        out["mean_auroc"] = float(valid.mean()) if len(valid) else float("nan")
    return out


# --------------------------------------------------------------------------------------------------
# Tables


def _cell(value: object) -> str:
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return "nan" if math.isnan(value) else f"{value:.4f}"
    return str(value).replace("|", "\\|")


def to_markdown(df: pd.DataFrame) -> str:
    """A GitHub Markdown table of ``df`` (floats to 4 decimals, numbers right-aligned).

    pandas' own ``to_markdown`` needs the ``tabulate`` package, which splatkit does not depend on.
    """
    header = [str(c) for c in df.columns]
    body = [[_cell(v) for v in row] for row in df.itertuples(index=False, name=None)]
    numeric = [pd.api.types.is_numeric_dtype(df[c]) for c in df.columns]
    widths = [max([len(h), 3, *(len(r[i]) for r in body)]) for i, h in enumerate(header)]

    def line(cells: list[str]) -> str:
        padded = [c.rjust(w) if num else c.ljust(w) for c, w, num in zip(cells, widths, numeric)]
        return "| " + " | ".join(padded) + " |"

    rule = (
        "|"
        + "|".join(("-" * (w + 1) + ":") if num else ("-" * (w + 2)) for w, num in zip(widths, numeric))
        + "|"
    )
    return "\n".join([line(header), rule, *(line(r) for r in body)]) + "\n"


def json_value(value: object) -> object:
    """A JSON-safe scalar: numpy numbers to Python, NaN to None (JSON has no NaN)."""
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return None if math.isnan(value) else float(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def write_tables(df: pd.DataFrame, out_stem: str | Path) -> None:
    """Write ``df`` as ``<out_stem>.csv``, ``<out_stem>.md`` and ``<out_stem>.json``.

    The JSON is a list of row objects (NaN written as null). Parent folders are created; each
    file is written to a temporary name and renamed.
    """
    out_stem = Path(out_stem)
    out_stem.parent.mkdir(parents=True, exist_ok=True)
    base = str(out_stem)  # not with_suffix: a stem like "scene.v2" must keep its dot
    records = [{k: json_value(v) for k, v in row.items()} for row in df.to_dict(orient="records")]
    write_text_atomic(Path(base + ".csv"), df.to_csv(index=False))
    write_text_atomic(Path(base + ".md"), to_markdown(df))
    write_text_atomic(Path(base + ".json"), json.dumps(records, indent=2) + "\n")


def write_summary(summary: Mapping[str, object], path: str | Path) -> None:
    """Write a :func:`summarize` dict as JSON (NaN as null), via a temporary name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps({k: json_value(v) for k, v in summary.items()}, indent=2) + "\n")
