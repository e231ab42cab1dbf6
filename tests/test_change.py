"""The change pipeline end to end on the tiny synthetic instance (few iterations), caching and bad input."""

import json
import warnings
from dataclasses import replace

import numpy as np
import pytest
from PIL import Image

from splatkit.change import DetectConfig, Pipeline, change_targets, render_masks, render_views
from splatkit.cli import main
from splatkit.datasets.paslcd import load_instance

FAST = DetectConfig(ref_iterations=200, change_iterations=100, aug_iterations=60)


@pytest.fixture(scope="module")
def instance(tiny_suite):
    return load_instance(tiny_suite / "Tiny" / "Instance_1")


@pytest.fixture(scope="module")
def first_run(tiny_run):
    """The session's shared tiny run (tests/conftest.py), made with FAST."""
    assert tiny_run.config.ref_iterations == FAST.ref_iterations
    return tiny_run.run_dir, tiny_run


def test_pipeline_outputs_and_metrics(first_run, instance):
    run, result = first_run
    summary = result.summary
    stems = sorted(p.stem for p in (run / "masks" / "binary").iterdir())
    assert stems == sorted(v.name.rsplit(".", 1)[0] for v in instance.inference)
    for sub in ("candidates/feature", "candidates/structure", "candidates/combined", "renders/reference", "grid"):
        assert len(list((run / sub).iterdir())) == len(instance.inference), sub
    grid = Image.open(run / "grid" / f"{stems[0]}.png")
    assert grid.width > 7 * instance.inference[0].camera.width  # 7 panels side by side
    methods = {m["method"]: m for m in json.loads((run / "metrics.json").read_text())["methods"]}
    assert set(methods) == {"Feature Diff", "Per-view F&S", "Change-3DGS", "Change-3DGS +aug",
                            "Change-3DGS +aug +alpha"}
    assert all(0.0 <= m["miou"] <= 1.0 for m in methods.values())
    assert summary["n_gaussians"] == len(result.g_final)
    assert (run / "change_3dgs.ply").is_file() and (run / "reference_3dgs.ply").is_file()


def test_binary_mask_rule(first_run, instance):
    _, result = first_run
    cams = [v.camera for v in instance.inference]
    maps = render_masks(result.g_final, cams)
    expected = (maps.change >= 0.5) & (maps.alpha >= 0.5)
    np.testing.assert_array_equal(maps.binary.astype(bool), expected)
    unfiltered = render_masks(result.g_final, cams, alpha_filter=False)
    np.testing.assert_array_equal(unfiltered.binary.astype(bool), maps.change >= 0.5)


def test_alpha_filter_uses_the_reference_alpha_when_given(first_run, instance):
    """The paper's A_ren is 3DGS_ref's alpha: where the reference has no Gaussians, no change survives."""
    _, result = first_run
    cams = [v.camera for v in instance.inference]
    # A reference that covers only the left part of the scene (x below its median).
    left = result.g_ref.subset(result.g_ref.means[:, 0] < result.g_ref.means[:, 0].median())
    maps = render_masks(result.g_final, cams, reference=left)
    _, left_alpha, _ = render_views(left, cams)
    np.testing.assert_array_equal(maps.alpha, left_alpha)
    np.testing.assert_array_equal(maps.binary.astype(bool), (maps.change >= 0.5) & (left_alpha >= 0.5))
    own = render_masks(result.g_final, cams)
    assert (left_alpha < 0.5).any() and maps.binary.sum() < own.binary.sum()
    np.testing.assert_array_equal(maps.change, own.change)  # the reference only filters
    _, ref_alpha, _ = render_views(result.g_ref, cams)
    np.testing.assert_array_equal(result.maps.alpha, ref_alpha)  # what the pipeline filters with


def test_change_model_keeps_colour_model_and_learns_change(first_run):
    _, result = first_run
    assert result.g_final.has_change and not result.g_ref.has_change
    # The augmentation stage only fine-tunes the change channels.
    assert np.array_equal(result.g_final.means.numpy(), result.g_change.means.numpy())
    assert not np.array_equal(result.g_final.change.numpy(), result.g_change.change.numpy())


def _copy_of(run, tmp_path):
    """A private copy of the shared run folder, for tests that run other settings into it."""
    import shutil

    return shutil.copytree(run, tmp_path / "run")


def test_rerun_is_cached_and_option_change_reruns_only_downstream(first_run, instance, tmp_path):
    run = _copy_of(first_run[0], tmp_path)
    again = Pipeline(instance, run, FAST, progress=False).run()
    assert again.stage_seconds["reference"] == 0.0 and again.stage_seconds["change"] == 0.0
    no_alpha = Pipeline(instance, run, replace(FAST, alpha_filter=False), progress=False).run()
    assert no_alpha.stage_seconds["augment"] == 0.0  # alpha filtering is a rendering option only
    other = Pipeline(instance, run, replace(FAST, masks="s"), progress=False).run()
    assert other.stage_seconds["reference"] == 0.0 and other.stage_seconds["candidates"] == 0.0
    assert other.stage_seconds["change"] > 0.0
    fewer_views = replace(instance, inference=instance.inference[:3])
    subset = Pipeline(fewer_views, run, FAST, progress=False).run()
    assert subset.stage_seconds["reference"] == 0.0  # 3DGS_ref depends on the reference capture only
    assert subset.stage_seconds["candidates"] > 0.0


def test_change_targets_binarise_at_the_cut_or_pass_through():
    masks = np.array([[[0.0, 0.49, 0.5, 0.7, 1.0]]], np.float32)
    np.testing.assert_array_equal(change_targets(masks, FAST), [[[0, 0, 1, 1, 1]]])
    np.testing.assert_array_equal(change_targets(masks, replace(FAST, change_target="continuous")), masks)
    with pytest.raises(ValueError, match="change_target"):
        DetectConfig(change_target="soft")


def test_binary_targets_render_a_stronger_change_than_continuous_ones(first_run, instance, tmp_path):
    binary = first_run[1]
    run = _copy_of(first_run[0], tmp_path)
    continuous = Pipeline(instance, run, replace(FAST, change_target="continuous"), progress=False).run()
    assert continuous.stage_seconds["reference"] == 0.0
    assert continuous.stage_seconds["change"] > 0.0  # the targets differ, so does the change stage's key
    marked = binary.inf_masks.combined >= 0.5
    # Fitted to 1 instead of M_FS (mostly 0.5-0.8), the change stream renders more change where views agree.
    assert binary.maps.change[marked].mean() > 1.05 * continuous.maps.change[marked].mean()


def test_external_empty_masks_still_produce_outputs(instance, tmp_path):
    masks = tmp_path / "external"
    masks.mkdir()
    h, w = instance.inference[0].camera.height, instance.inference[0].camera.width
    for v in instance.inference:
        Image.fromarray(np.zeros((h, w), np.uint8)).save(masks / f"{v.name.rsplit('.', 1)[0]}.png")
    cfg = replace(FAST, ref_iterations=50, change_iterations=30, aug_iterations=0, masks=f"external:{masks}",
                  feature_size=224)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = Pipeline(instance, tmp_path / "run", cfg, progress=False).run()
    assert any("empty" in str(w.message) for w in caught)
    assert result.maps.binary.shape[0] == len(instance.inference)


def test_detect_cli(tiny_suite, tmp_path, capsys):
    out = tmp_path / "cli_run"
    code = main(["detect", str(tiny_suite / "Tiny" / "Instance_1"), "--out", str(out), "--ref-iters", "30",
                 "--change-iters", "20", "--aug-iters", "10", "--feature-size", "224", "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "Change-3DGS" in printed and "miou" in printed
    assert (out / "metrics.json").is_file()


def test_detect_cli_bad_input(tmp_path, capsys):
    assert main(["detect", str(tmp_path / "missing"), "--out", str(tmp_path / "o"), "--quiet"]) == 1
    assert "not found" in capsys.readouterr().err
    with pytest.raises(ValueError, match="masks must be"):
        DetectConfig(masks="x")


def test_change_lr_keeps_the_papers_reach():
    paper = DetectConfig()
    assert paper.effective_change_lr == pytest.approx(2.5e-3 / 20)  # the paper's value at 3000 + 3000 steps
    assert replace(paper, change_iterations=1000, aug_iterations=500).effective_change_lr == pytest.approx(5e-4)
    fixed = replace(paper, max_gaussians=None)  # train_config needs a resolved Gaussian budget
    assert replace(fixed, change_lr=1e-3).train_config("change").change_lr == 1e-3
    assert fixed.train_config("augment").change_lr == paper.effective_change_lr



def test_change_schedule_places_the_change_stage_after_the_reference():
    fixed = DetectConfig(ref_iterations=1500, change_iterations=750, max_gaussians=None)
    assert replace(fixed, change_schedule="continue").train_config("change").start_step == 1500
    assert replace(fixed, change_schedule="restart").train_config("change").start_step == 0
    assert fixed.train_config("reference").start_step == 0
    assert fixed.train_config("augment").start_step == 0  # no densification or reset there
    with pytest.raises(ValueError, match="change_schedule"):
        DetectConfig(change_schedule="resume")

def test_auto_gaussian_budget_is_one_per_reference_pixel(instance):
    """``max_gaussians="auto"`` resolves to W x H of a reference image; explicit values pass through."""
    cam = instance.reference[0].camera
    resolved = DetectConfig().resolved(instance)
    assert resolved.max_gaussians == cam.width * cam.height
    assert resolved.train_config("reference").max_gaussians == cam.width * cam.height
    assert DetectConfig(max_gaussians=1234).resolved(instance).max_gaussians == 1234
    assert DetectConfig(max_gaussians=None).resolved(instance).train_config("change").max_gaussians is None
    with pytest.raises(ValueError, match="resolve"):
        DetectConfig().train_config("reference")
    with pytest.raises(ValueError, match="max_gaussians"):
        DetectConfig(max_gaussians=0)


def test_hull_seeds_go_to_the_added_object(first_run, instance):
    """Fed the true masks, the seeds fill the added object's box and stay out of the removed and recoloured ones."""
    from splatkit.change import add_hull_seeds

    _, result = first_run
    truth = np.stack([v.gt_mask() for v in instance.inference]).astype(np.float32)
    init = result.g_ref.with_change(0, value=0.5, opacity=0.1)
    seeded = add_hull_seeds(init, instance, truth, FAST)
    seeds = seeded.means[len(init):].numpy()
    np.testing.assert_array_equal(seeded.means[:len(init)].numpy(), init.means.numpy())
    inside = {}
    for change in json.loads((instance.root / "scene.json").read_text())["changes"]:
        lo, hi = np.array(change["box_post"] or change["box_pre"]) + [[-0.05], [0.05]]
        inside[change["type"]] = int(np.all((seeds >= lo) & (seeds <= hi), axis=1).sum())
    assert inside["add"] >= 20
    assert inside["remove"] == 0 and inside["recolor"] == 0
    assert seeded.has_change and len(seeded.change) == len(seeded)


def test_hull_seeds_skip_with_a_warning_when_the_reference_is_not_in_view(first_run, instance):
    from splatkit.change import add_hull_seeds

    _, result = first_run
    away = result.g_ref.with_change(0, value=0.5, opacity=0.1)
    away = replace(away, means=away.means + 1000.0)  # nothing in front of any inference camera
    truth = np.stack([v.gt_mask() for v in instance.inference]).astype(np.float32)
    with pytest.warns(UserWarning, match="no hull seeds"):
        assert add_hull_seeds(away, instance, truth, FAST) is away


def test_render_cli_filters_with_the_reference_it_is_given(first_run, instance, tmp_path):
    from splatkit.masks import read_mask

    _, result = first_run
    model, reference = result.g_final.save_ply(tmp_path / "change.ply"), result.g_ref.save_ply(tmp_path / "ref.ply")
    out = tmp_path / "out"
    assert main(["render", str(model), "--cameras", str(instance.root), "--out", str(out), "--which", "inference",
                 "--reference", str(reference)]) == 0
    expected = render_masks(result.g_final, [v.camera for v in instance.inference], reference=result.g_ref).binary
    for view, mask in zip(instance.inference, expected):
        written = read_mask(out / "mask" / f"{view.name.rsplit('.', 1)[0]}.png")
        np.testing.assert_array_equal(written >= 0.5, mask >= 0.5)


def test_final_method_beats_feature_difference(first_run, instance):
    """The method's point, on the tiny scene at FAST settings: the lifted, alpha-filtered mask scores above
    the per-view Feature Difference baseline (measured: Feature Diff 0.069 mIoU, final 0.198)."""
    from splatkit.eval import evaluate_masks, summarize

    _, result = first_run
    gts = {v.name: v.gt_mask() for v in instance.inference}
    names = [v.name for v in instance.inference]

    def miou(pred):
        return summarize(evaluate_masks(dict(zip(names, pred)), gts))["miou"]

    feature_diff, final = miou(result.inf_masks.feature_diff), miou(result.maps.binary)
    print(f"Feature Diff {feature_diff:.3f}, final {final:.3f}")
    assert final >= feature_diff + 0.08, (feature_diff, final)


def test_relight_option_changes_the_candidates_but_not_feature_difference(first_run, instance, tmp_path):
    run = _copy_of(first_run[0], tmp_path)
    relit = Pipeline(instance, run, replace(FAST, relight="affine"), progress=False).run()
    assert relit.stage_seconds["reference"] == 0.0 and relit.stage_seconds["candidates"] > 0.0
    plain = first_run[1].inf_masks
    np.testing.assert_array_equal(relit.inf_masks.feature_diff, plain.feature_diff)  # the baseline stays the paper's
    assert not np.array_equal(relit.inf_masks.structure, plain.structure)
