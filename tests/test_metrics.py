"""Metrics against hand-computed cases, and the ``splatkit eval`` command end to end."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from splatkit.cli import main
from splatkit.eval import (
    change_f1,
    change_iou,
    confusion,
    evaluate_masks,
    pixel_auroc,
    pooled_auroc,
    summarize,
    to_markdown,
    write_tables,
)


def grid(rows: list[str]) -> np.ndarray:
    """A mask from a picture: '#' is change."""
    return np.array([[c == "#" for c in r] for r in rows])


GT = grid(["##..", "##..", "....", "...."])  # 4 change pixels
PRED = grid(["#...", "##..", "..#.", "..#."])  # 3 hits, 2 false alarms, 1 miss


def test_confusion_iou_f1_hand_case():
    assert confusion(PRED, GT) == {"tp": 3, "fp": 2, "fn": 1, "tn": 10}
    assert change_iou(PRED, GT) == pytest.approx(3 / 6)
    assert change_f1(PRED, GT) == pytest.approx(6 / 9)


def test_continuous_prediction_binarised_at_half():
    scores = np.where(PRED, 0.5, 0.49)  # 0.5 counts as change, 0.49 does not
    assert confusion(scores, GT) == confusion(PRED, GT)


@pytest.mark.parametrize(
    ("pred", "gt", "iou", "f1"),
    [
        (np.zeros((3, 3)), np.zeros((3, 3)), 1.0, 1.0),  # nothing to find, nothing claimed
        (np.eye(3), np.zeros((3, 3)), 0.0, 0.0),  # only false alarms
        (np.zeros((3, 3)), np.eye(3), 0.0, 0.0),  # only misses
        (np.eye(3), np.eye(3), 1.0, 1.0),
    ],
)
def test_empty_conventions(pred, gt, iou, f1):
    assert change_iou(pred, gt) == iou
    assert change_f1(pred, gt) == f1


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="shape"):
        confusion(np.zeros((2, 2)), np.zeros((2, 3)))


def test_auroc_hand_case_with_ties():
    # positives 0.8, 0.4; negatives 0.4, 0.1, 0.1. Pairs (pos > neg): 0.8 beats all 3, 0.4 beats
    # the two 0.1 and ties the 0.4 (one half) -> (3 + 2.5) / 6.
    scores = np.array([0.8, 0.4, 0.4, 0.1, 0.1])
    gt = np.array([1, 1, 0, 0, 0])
    assert pixel_auroc(scores, gt) == pytest.approx(5.5 / 6)


def test_auroc_extremes_and_undefined():
    gt = np.array([0, 0, 1, 1])
    assert pixel_auroc(np.array([0.1, 0.2, 0.3, 0.4]), gt) == 1.0
    assert pixel_auroc(np.array([0.4, 0.3, 0.2, 0.1]), gt) == 0.0
    assert pixel_auroc(np.full(4, 0.7), gt) == 0.5
    assert math.isnan(pixel_auroc(np.array([0.1, 0.9]), np.zeros(2)))


def test_auroc_matches_pairwise_definition():
    rng = np.random.default_rng(3)
    scores = rng.integers(0, 5, 60) / 4.0  # many ties
    gt = rng.random(60) < 0.4
    pos, neg = scores[gt], scores[~gt]
    expected = ((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (
        pos.size * neg.size
    )
    assert pixel_auroc(scores, gt) == pytest.approx(expected)
    assert pooled_auroc({"a": scores[:30], "b": scores[30:]}, {"a": gt[:30], "b": gt[30:]}) == pytest.approx(
        expected
    )


def test_evaluate_and_summarize_mean_over_images():
    preds = {"b": PRED.astype(float), "a": np.zeros((4, 4))}
    gts = {"a": np.zeros((4, 4)), "b": GT}
    df = evaluate_masks(preds, gts)
    assert list(df["name"]) == ["a", "b"]
    assert list(df.columns) == ["name", "iou", "f1", "tp", "fp", "fn"]  # binary maps: no AUROC
    s = summarize(df)
    # mean of per-image IoU (1 and 0.5), not the pooled 3 / 6
    assert s == pytest.approx(
        {"n_images": 2, "miou": 0.75, "mf1": (1 + 6 / 9) / 2, "mean_fp": 1.0, "mean_fn": 0.5}
    )


def test_evaluate_continuous_adds_auroc_and_names_missing():
    scores = np.where(GT, 0.9, 0.2)
    df = evaluate_masks({"x": scores, "e": np.full((4, 4), 0.3)}, {"x": GT, "e": np.zeros((4, 4))})
    assert df.set_index("name")["auroc"]["x"] == 1.0
    assert math.isnan(df.set_index("name")["auroc"]["e"])  # single-class gt
    assert summarize(df)["mean_auroc"] == 1.0  # NaN rows skipped
    with pytest.raises(ValueError, match="no prediction for 1 .*: y"):
        evaluate_masks({"x": scores}, {"x": GT, "y": GT})


def test_markdown_and_write_tables(tmp_path):
    df = pd.DataFrame({"name": ["a|b", "c"], "iou": [0.5, float("nan")], "fp": [3, 10]})
    md = to_markdown(df)
    lines = md.splitlines()
    assert lines[0].split("|")[1].strip() == "name"
    assert lines[1].startswith("|---") and lines[1].endswith(":|")  # numbers right-aligned
    assert "a\\|b" in lines[2] and "0.5000" in lines[2] and "nan" in lines[3]
    write_tables(df, tmp_path / "sub" / "t.v2")
    assert (tmp_path / "sub" / "t.v2.md").read_text() == md
    assert pd.read_csv(tmp_path / "sub" / "t.v2.csv")["fp"].tolist() == [3, 10]
    assert json.loads((tmp_path / "sub" / "t.v2.json").read_text())[1] == {"name": "c", "iou": None, "fp": 10}


def save_png(path, mask, bits=8):
    if bits == 8:
        Image.fromarray((mask * 255).astype(np.uint8)).save(path)
    else:
        Image.fromarray((mask * 65535).astype(np.uint16)).save(path)


def test_eval_command(tmp_path, capsys):
    gt_dir, pred_dir, out = tmp_path / "gt", tmp_path / "pred", tmp_path / "out"
    gt_dir.mkdir()
    pred_dir.mkdir()
    save_png(gt_dir / "test_0.png", GT.astype(float))
    save_png(gt_dir / "test_1.png", np.zeros((4, 4)))
    save_png(pred_dir / "test_0.jpg.png", np.zeros((4, 4)))  # stem "test_0.jpg": not a match
    # matched by stem across extensions; 16-bit; twice the size -> resized (nearest)
    save_png(pred_dir / "test_0.tif", np.kron(PRED.astype(float), np.ones((2, 2))), bits=16)
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(pred_dir / "test_1.png")
    assert main(["eval", "--gt", str(gt_dir), "--pred", str(pred_dir), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "resized (nearest)" in captured.err and "ignoring 1" in captured.err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["miou"] == pytest.approx((0.5 + 1.0) / 2)
    assert (out / "per_image.csv").exists() and (out / "per_image.md").exists()


def test_eval_command_missing_prediction(tmp_path, capsys):
    (tmp_path / "gt").mkdir()
    (tmp_path / "pred").mkdir()
    save_png(tmp_path / "gt" / "test_7.png", GT.astype(float))
    assert main(["eval", "--gt", str(tmp_path / "gt"), "--pred", str(tmp_path / "pred")]) == 1
    assert "no prediction for 1 of 1 ground-truth masks: test_7" in capsys.readouterr().err
