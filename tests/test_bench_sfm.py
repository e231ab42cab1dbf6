"""``splatkit bench sfm --detect``: the change pipeline on SfM poses vs true poses, scored on the same views."""

from __future__ import annotations

import json
import math
import shlex
import shutil
import sys
from dataclasses import replace

import pytest
from PIL import Image

from splatkit.bench.sfm_detect import (
    average_rows,
    check_masks_align,
    check_reusable,
    comparison_table,
    detect_markdown,
    detect_pair,
    relative_pct,
)
from splatkit.cli import build_parser, main
from splatkit.commands.detect import config_from_args
from splatkit.datasets.colmap import read_model, write_text_model
from splatkit.datasets.images import load_mask
from splatkit.datasets.paslcd import load_instance
from splatkit.eval import evaluate_masks, summarize

# Detect at 128x72 (the tiny suite's size) on images SfM can handle: at 128x72 itself the tiny
# scene's reference reconstructs with 14 of 16 views and ~115 deg of rotation error (see test_sfm).
DETECT = ["--ref-iters", "30", "--change-iters", "20", "--aug-iters", "10", "--max-gaussians", "5000",
          "--downscale", "2", "--quiet"]
FINAL = "Change-3DGS +aug +alpha"
NAME = "Tiny/Instance_1"


def _config(argv):
    """The DetectConfig that ``splatkit ARGV`` (a ``bench sfm`` command line) hands the benchmark."""
    return config_from_args(build_parser().parse_args(argv))


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    """The tiny suite rendered at 256x144 (same scene and cameras as ``tiny_suite``)."""
    from splatkit.synth import generate_suite

    return generate_suite("tiny", tmp_path_factory.mktemp("suite256"), seed=0, size=(256, 144), progress=False)


@pytest.fixture(scope="module")
def bench(suite, tmp_path_factory):
    """``splatkit bench sfm --detect`` on the suite: ``(out, return code, command line)``."""
    out = tmp_path_factory.mktemp("bench_sfm")
    argv = ["bench", "sfm", "--suite", str(suite), "--out", str(out), "--threads", "2", "--detect", *DETECT]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "argv", ["splatkit", *argv])
        rc = main(argv)
    return out, rc, shlex.join(["splatkit", *argv])


def _drop_inference_view(instance_dir) -> str:
    """Remove one inference image from an instance (model and file), as if SfM had not registered it."""
    sparse = instance_dir / "sparse" / "0"
    model = read_model(sparse)
    drop = [c.name for c in model.cameras if "test" in c.name][2]
    write_text_model(sparse, [c for c in model.cameras if c.name != drop], model.points, model.colors)
    (instance_dir / "images" / drop).unlink()
    return drop


def test_cli_reports_both_runs_per_method(bench):
    out, rc, command = bench
    assert rc == 0
    md = (out / "sfm_detect.md").read_text()
    assert md.splitlines()[:3] == ["```", command, "```"]
    assert "same inference views" in md and "Average" in md
    doc = json.loads((out / "sfm_detect.json").read_text())
    registration = json.loads((out / "sfm.json").read_text())
    for record in (doc, registration):  # provenance at the top of both
        assert {"git_commit", "git_dirty"} <= record.keys()
        assert record["git_commit"] == record["provenance"]["git_commit"]
    assert doc["provenance"]["config"]["ref_iterations"] == 30
    assert [r["instance"] for r in registration["instances"]] == [NAME]
    row = doc["instances"][0]
    assert row["instance"] == NAME and row["n_inference"] == 6
    assert row["inference"]["rotation_deg_median"] < 1.0  # a real registration, not a broken one
    records = {r["method"]: r for r in doc["comparison"]}
    assert {"Feature Diff", "Per-view F&S", FINAL} <= set(records)
    assert all(f"{m} {k}" in md for m in ("Feature Diff", "Per-view F&S", FINAL) for k in ("mIoU", "F1"))
    for method, r in records.items():
        assert r["n_views_true"] == r["n_views_sfm"] == row["n_inference"] == len(row["detect"]["views"])
        for k in ("miou", "mf1"):
            assert 0 <= r[f"{k}_true"] <= 1 and 0 <= r[f"{k}_sfm"] <= 1
            assert r[f"{k}_true"] == row["detect"]["true"][method][k]
            assert r[f"{k}_sfm"] == row["detect"]["sfm"][method][k]
            if r[f"{k}_true"]:
                assert r[f"{k}_rel_pct"] == pytest.approx(100 * (r[f"{k}_sfm"] - r[f"{k}_true"]) / r[f"{k}_true"])
    assert (out / "true_runs" / NAME / "metrics.json").is_file()
    assert (out / "sfm_runs" / NAME / "metrics.json").is_file()


def test_registered_images_line_up_with_their_gt_masks(bench, suite, tmp_path):
    out, _, _ = bench
    registered, truth = load_instance(out / NAME), load_instance(suite / NAME)
    check_masks_align(registered, truth)  # a gt mask of the same stem, images of the originals' size
    assert all(v.mask_path.stem == v.image_path.stem for v in registered.inference)
    copy = tmp_path / "Tiny" / "Instance_1"
    shutil.copytree(out / NAME, copy)
    image = copy / "images" / registered.inference[1].name
    Image.open(image).crop((0, 0, 255, 143)).save(image)  # as COLMAP's undistortion crops without keep_size
    with pytest.raises(ValueError, match="do not line up"):
        check_masks_align(load_instance(copy), truth)
    # In the benchmark that is a failed instance, found before any run starts.
    row = {"instance": NAME, "truth_dir": str(suite / NAME), "instance_dir": str(copy)}
    det = detect_pair(row, _config(["bench", "sfm", "--detect", *DETECT]), tmp_path / "t",
                      tmp_path / "s")
    assert "255x143, the original is 256x144" in det["error"] and not (tmp_path / "t").exists()


def test_both_runs_are_scored_on_the_views_sfm_registered(bench, suite, tmp_path):
    out, _, _ = bench
    sfm_dir = tmp_path / "Tiny" / "Instance_1"
    shutil.copytree(out / NAME, sfm_dir)
    dropped = _drop_inference_view(sfm_dir)
    config = _config(["bench", "sfm", "--detect", *DETECT])
    row = {"instance": NAME, "truth_dir": str(suite / NAME), "instance_dir": str(sfm_dir)}
    true_run = out / "true_runs" / NAME  # made by the fixture with the same options: every stage cached
    det = detect_pair(row, config, true_run, tmp_path / "sfm_run")
    assert "error" not in det
    n_all = json.loads((true_run / "metrics.json").read_text())["n_inference"]
    assert len(det["views"]) == n_all - 1 and dropped.rsplit(".", 1)[0] not in det["views"]
    for method in det["true"]:
        assert det["true"][method]["n_images"] == det["sfm"][method]["n_images"] == n_all - 1
    # The true-pose score is the written masks of the true run, on the remaining views only.
    gt_dir, pred_dir = suite / NAME / "gt_mask", true_run / "masks" / "binary"
    preds = {s: load_mask(pred_dir / f"{s}.png") for s in det["views"]}
    gts = {s: load_mask(gt_dir / f"{s}.png", preds[s].shape[::-1]) for s in det["views"]}  # at the run's size
    per_image = evaluate_masks(preds, gts)
    assert det["true"][FINAL]["miou"] == pytest.approx(summarize(per_image)["miou"])


def _row(name, scores_true, scores_sfm, n=4):
    pose = {"rotation_deg_median": 0.5, "center_rel_median": 0.01}

    def scores(pairs):
        return {m: {"n_images": n, "miou": iou, "mf1": f1} for m, (iou, f1) in pairs.items()}

    return {"instance": name, "n_reference": 10, "n_reference_total": 10, "n_inference": n, "n_inference_total": 5,
            "reference": pose, "inference": pose,
            "detect": {"views": [f"test_{i}" for i in range(n)], "true": scores(scores_true),
                       "sfm": scores(scores_sfm)}}


def test_relative_difference_average_and_failures():
    rows = [
        _row("A/Instance_1", {"Feature Diff": (0.5, 0.6), FINAL: (0.4, 0.5)}, {"Feature Diff": (0.45, 0.66),
                                                                                FINAL: (0.4, 0.4)}),
        _row("B/Instance_1", {"Feature Diff": (0.3, 0.4), FINAL: (0.2, 0.3)}, {"Feature Diff": (0.15, 0.2),
                                                                                FINAL: (0.3, 0.3)}),
        {"instance": "C/Instance_1", "error": "none of the 5 inference images could be registered",
         "n_reference_total": 10, "n_inference_total": 5},
    ]
    long = comparison_table(rows).set_index(["instance", "method"])
    assert set(long.index.get_level_values(0)) == {"A/Instance_1", "B/Instance_1"}
    assert long.loc[("A/Instance_1", "Feature Diff"), "miou_rel_pct"] == pytest.approx(-10.0)
    assert long.loc[("A/Instance_1", "Feature Diff"), "mf1_rel_pct"] == pytest.approx(10.0)
    assert long.loc[("B/Instance_1", FINAL), "miou_rel_pct"] == pytest.approx(50.0)
    avg = average_rows(comparison_table(rows)).set_index("method")
    assert avg.loc["Feature Diff", "miou_true"] == pytest.approx(0.4)
    assert avg.loc["Feature Diff", "miou_sfm"] == pytest.approx(0.3)
    assert avg.loc["Feature Diff", "miou_rel_pct"] == pytest.approx(-25.0)  # of the means, not a mean of ratios
    md = detect_markdown(rows, comparison_table(rows), "splatkit bench sfm --detect")
    assert "0.500 / 0.450 (-10.0%)" in md and "0.400 / 0.300 (-25.0%)" in md
    assert "C/Instance_1: registration failed: none of the 5" in md
    assert "over the 2 instance(s)" in md and "1 failed" in md
    assert f"Target: {FINAL} on SfM poses within 10% " in md and "mIoU +16.7%, F1 -12.5%: not met" in md
    assert math.isnan(relative_pct(0.0, 0.2)) and relative_pct(0.2, 0.1) == pytest.approx(-50.0)


def test_true_runs_with_other_settings_are_not_overwritten(tiny_suite, tmp_path):
    instance = tiny_suite / NAME
    (tmp_path / "metrics.json").write_text(json.dumps({"config": {"ref_iterations": 1500, "seed": 0,
                                                                  "change_target": "binary", "hull_seeds": True,
                                                                  "init_points": "interpolated"}}))
    check_reusable(tmp_path, _config(["bench", "sfm", "--ref-iters", "1500"]), instance)
    with pytest.raises(ValueError, match="ref_iterations 1500 there, 30 now"):
        check_reusable(tmp_path, _config(["bench", "sfm", "--ref-iters", "30"]), instance)


def test_runs_from_before_an_option_count_with_the_behaviour_they_had(tiny_suite, tmp_path):
    from splatkit.change import DetectConfig

    instance = tiny_suite / NAME
    (tmp_path / "metrics.json").write_text(json.dumps({"config": {"ref_iterations": 1500}}))
    with pytest.raises(ValueError, match="change_target 'continuous' there, 'binary' now"):
        check_reusable(tmp_path, DetectConfig(ref_iterations=1500), instance)
    old = DetectConfig(ref_iterations=1500, change_target="continuous", hull_seeds=False, init_points="sparse")
    check_reusable(tmp_path, old, instance)
    with pytest.raises(ValueError, match="init_points 'sparse' there, 'interpolated' now"):
        check_reusable(tmp_path, replace(old, init_points="interpolated"), instance)
    with pytest.raises(ValueError, match="hull_seeds False there, True now"):
        check_reusable(tmp_path, DetectConfig(ref_iterations=1500, change_target="continuous",
                                              init_points="sparse"), instance)


def test_auto_settings_are_compared_as_the_run_decided_them(tiny_suite, tmp_path):
    # A run records init_points and max_gaussians as decided for its instance ("auto" is "sparse" for
    # a true-pose instance), so "auto" must match them and an explicit other value must not.
    import splatkit
    from splatkit.change import DetectConfig

    instance = tiny_suite / NAME
    run = tmp_path / "run"
    same = DetectConfig(ref_iterations=2, change_iterations=2, aug_iterations=1)
    splatkit.detect(instance, out=run, config=replace(same, init_points="auto"), progress=False)
    recorded = json.loads((run / "metrics.json").read_text())["config"]
    assert recorded["init_points"] == "sparse" and recorded["max_gaussians"] != "auto"
    check_reusable(run, replace(same, init_points="auto"), instance)
    check_reusable(run, replace(same, init_points="sparse"), instance)
    with pytest.raises(ValueError, match="init_points 'sparse' there, 'interpolated' now"):
        check_reusable(run, replace(same, init_points="interpolated"), instance)


def _bench_again(suite, out, *extra) -> tuple[int, dict]:
    argv = ["bench", "sfm", "--suite", str(suite), "--out", str(out), "--threads", "2", "--reuse-registrations", *extra]
    rc = main(argv)
    return rc, json.loads((out / "sfm.json").read_text())["instances"][0]


def test_reuse_keeps_a_registration_made_with_the_same_settings(bench, suite, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(bench[0] / NAME, out / NAME)
    stamp = (out / NAME / "registration.json").stat().st_mtime_ns
    rc, row = _bench_again(suite, out)
    assert rc == 0 and row["reused"] is True
    assert (out / NAME / "registration.json").stat().st_mtime_ns == stamp
    first = json.loads((bench[0] / "sfm.json").read_text())["instances"][0]
    assert row["reference"] == pytest.approx(first["reference"])  # same poses, same errors
    rc, row = _bench_again(suite, out, "--mapper", "global")
    assert rc == 1 and "registered with other settings (mapper 'incremental' there, 'global' now)" in row["error"]
    assert (out / NAME / "registration.json").stat().st_mtime_ns == stamp


def test_reuse_of_a_corrupt_report_names_the_file(suite, tmp_path):
    (tmp_path / NAME).mkdir(parents=True)
    (tmp_path / NAME / "registration.json").write_text("{not json")
    rc, row = _bench_again(suite, tmp_path)
    assert rc == 1 and "registration.json: not a registration report" in row["error"]
