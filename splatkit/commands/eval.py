"""``splatkit eval --gt DIR --pred DIR [--out DIR]``: score a folder of change masks.

Files are matched by stem (``gt_mask/test_003.png`` is scored against ``pred/test_003.png``,
``.jpg``, ``.npy`` ...), as the authors' evaluation does. Every ground-truth image needs a
prediction; extra predictions are ignored with a note. Predictions are binarised at 0.5 (an
8-bit PNG at >= 128); a prediction of another size than its ground truth is resized to it
(nearest) with a warning. Writes ``per_image.{csv,md,json}`` and ``summary.json`` to ``--out``
(default: ``<PRED>_eval`` beside the prediction folder) and prints the tables.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from splatkit.eval import evaluate_masks, summarize, to_markdown, write_summary, write_tables
from splatkit.masks import index_by_stem, read_mask, resize_nearest


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "eval",
        help="score predicted change masks against ground truth (mIoU, F1, FP/FN, AUROC)",
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--gt", required=True, type=Path, help="folder of ground-truth masks")
    parser.add_argument("--pred", required=True, type=Path, help="folder of predicted masks or change maps")
    parser.add_argument("--out", type=Path, default=None, help="where the tables go (default: <PRED>_eval)")
    parser.set_defaults(func=handler)
    return parser


def load_pairs(
    gt_dir: Path, pred_dir: Path
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], list[str]]:
    """Ground truth and predictions keyed by stem, predictions at their ground truth's size.

    Returns
    -------
    gts, preds : dict of str to np.ndarray
        (H, W) float32 maps in [0, 1].
    notes : list of str
        Warnings for the user (resized predictions, ignored extra files).

    Raises
    ------
    FileNotFoundError
        A folder is missing, the ground-truth folder holds no mask, or predictions are missing
        for some ground-truth stems (named).
    """
    gt_files, pred_files = index_by_stem(gt_dir), index_by_stem(pred_dir)
    if not gt_files:
        raise FileNotFoundError(f"no mask files in ground-truth folder {gt_dir}")
    missing = sorted(set(gt_files) - set(pred_files))
    if missing:
        raise FileNotFoundError(
            f"{pred_dir}: no prediction for {len(missing)} of {len(gt_files)} ground-truth masks: "
            + ", ".join(missing)
        )
    notes = []
    extra = sorted(set(pred_files) - set(gt_files))
    if extra:
        notes.append(f"ignoring {len(extra)} prediction(s) without ground truth: {', '.join(extra)}")
    gts, preds = {}, {}
    for stem, gt_path in gt_files.items():
        gt = read_mask(gt_path)
        pred = read_mask(pred_files[stem])
        if pred.shape != gt.shape:
            notes.append(
                f"{pred_files[stem].name}: {pred.shape[1]}x{pred.shape[0]} prediction resized (nearest) "
                f"to the {gt.shape[1]}x{gt.shape[0]} ground truth"
            )
            pred = resize_nearest(pred, gt.shape)
        gts[stem], preds[stem] = gt, pred
    return gts, preds, notes


def handler(args: argparse.Namespace) -> int:
    gts, preds, notes = load_pairs(args.gt, args.pred)
    for note in notes:
        print(f"warning: {note}", file=sys.stderr)
    per_image = evaluate_masks(preds, gts)
    summary = summarize(per_image)
    out = args.out if args.out is not None else args.pred.parent / f"{args.pred.name}_eval"
    write_tables(per_image, out / "per_image")
    write_summary(summary, out / "summary.json")
    print(to_markdown(per_image))
    print(to_markdown(pd.DataFrame([summary])))
    print(f"tables written to {out}/ (per_image.csv, per_image.md, per_image.json, summary.json)")
    return 0
