"""``splatkit bench instances``: change-instance precision / recall over a runs root, and its figure."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from splatkit.bench import instances as bi
from splatkit.cli import main
from splatkit.gaussians import Gaussians, logit, rgb_to_sh

BOX_A = np.array([[0.3, 0.2, 0.1], [0.7, 0.6, 0.4]])  # true change, visible, clustered in both runs
BOX_B = np.array([[-1.6, -1.4, 0.2], [-1.2, -1.0, 0.6]])  # no true change: a false cluster in Instance_1
BOX_C = np.array([[1.2, -1.5, 0.0], [1.6, -1.1, 0.3]])  # true change seen by no inference view, never found
GRID_TILE = (8, 10)  # (h, w) of one tile of the fake grid rows


def _model(boxes, n_background: int = 1500, per_box: int = 200) -> Gaussians:
    """Unchanged Gaussians in [-2, 2]³ plus ``per_box`` changed ones (c̃ = 1, α̃ = 0.8) filling each box."""
    rng = np.random.default_rng(0)
    parts = [rng.uniform(-2, 2, size=(n_background, 3))] + [rng.uniform(b[0], b[1], size=(per_box, 3)) for b in boxes]
    points = np.concatenate(parts)
    n = len(points)
    change = np.r_[np.zeros(n_background), np.ones(per_box * len(boxes))]
    f32 = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    return Gaussians(
        means=f32(points), log_scales=f32(np.full((n, 3), np.log(0.01))), quats=f32(rng.normal(size=(n, 4))),
        opacity_logits=f32(rng.normal(size=n)), sh_dc=f32(rng.normal(size=(n, 3))), sh_rest=f32(np.zeros((n, 0, 3))),
        change=f32(rgb_to_sh(change)[:, None]), change_opacity_logits=f32(np.full(n, logit(0.8))),
    )


def _scene_json() -> dict:
    """The two changes in the layout of ``splatkit synth`` (an added box seen, a removed one unseen)."""
    views = ("test_000.png", "test_001.png")
    return {"generator": "fake", "changes": [
        {"type": "add", "group": "add", "category": "structural", "object": "box_1", "pre_uid": None,
         "post_uid": 1, "box_pre": None, "box_post": BOX_A.tolist(), "view_fraction": dict(zip(views, (0.0, 0.03)))},
        {"type": "remove", "group": "remove", "category": "structural", "object": "box_2", "pre_uid": 2,
         "post_uid": None, "box_pre": BOX_C.tolist(), "box_post": None, "view_fraction": dict.fromkeys(views, 0.0)},
    ]}


def _grid_row(value: int) -> np.ndarray:
    """A fake qualitative row: 7 tiles with 2-pixel white gaps, as ``report.qualitative_row`` lays it out."""
    h, w = GRID_TILE
    row = np.full((h, 7 * w + 12, 3), 255, np.uint8)
    for c in range(7):
        row[:, c * (w + 2):c * (w + 2) + w] = (value + 20 * c) % 256
    return row


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    """A runs root (Scene/Instance_1: clusters at A and B; Scene/Instance_2: at A) and its suite."""
    tmp = tmp_path_factory.mktemp("bench_instances")
    for instance, boxes in (("Instance_1", (BOX_A, BOX_B)), ("Instance_2", (BOX_A,))):
        run = tmp / "runs" / "Scene" / instance
        _model(boxes).save_ply(run / "change_3dgs.ply")
        for k, stem in enumerate(("test_001", "test_000")):
            (run / "grid").mkdir(exist_ok=True)
            Image.fromarray(_grid_row(40 * k)).save(run / "grid" / f"{stem}.png")
        truth = tmp / "suite" / "Scene" / instance / "scene.json"
        truth.parent.mkdir(parents=True)
        truth.write_text(json.dumps(_scene_json()))
    return tmp / "runs", tmp / "suite"


@pytest.fixture(scope="module")
def result(roots, tmp_path_factory):
    """The JSON, Markdown and figure of one ``splatkit bench instances`` call on :func:`roots`."""
    runs, suite = roots
    out = tmp_path_factory.mktemp("out")
    argv = ["bench", "instances", str(runs), "--suite", str(suite), "--out", str(out / "inst"),
            "--figure", str(out / "fig.png")]
    assert main(argv) == 0
    return json.loads((out / "inst.json").read_text()), (out / "inst.md").read_text(), out / "fig.png", argv


def test_per_run_precision_and_recall(result):
    doc = result[0]
    rows = {r["run"]: r for r in doc["runs"]}
    one, two = rows["Scene/Instance_1"], rows["Scene/Instance_2"]
    # Instance_1: A found, B false -> precision 1/2; A of {A, C} -> recall 1/2; A of the visible {A} -> 1.
    assert (one["n_pred"], one["n_true"], one["n_visible"], one["matched"]) == (2, 2, 1, 1)
    assert (one["precision"], one["recall"], one["recall_visible"]) == (0.5, 0.5, 1.0)
    assert (two["n_pred"], two["matched"], two["precision"], two["recall"], two["recall_visible"]) == (1, 1, 1.0,
                                                                                                       0.5, 1.0)
    assert [t["iou"] is not None for t in one["truth"]] == [True, False]
    assert 0.5 <= one["mean_iou"] <= 1.0 and one["eps"] > 0 and one["n_changed"] == 400


def test_micro_and_macro_totals(result):
    totals = {(t["group"], t["average"]): t for t in result[0]["totals"]}
    micro, macro = totals[("all", "micro")], totals[("all", "macro")]
    assert (micro["n_pred"], micro["n_true"], micro["matched"], micro["n_runs"]) == (3, 4, 2, 2)
    assert micro["precision"] == pytest.approx(2 / 3) and micro["recall"] == 0.5 and micro["recall_visible"] == 1.0
    assert macro["precision"] == 0.75 and macro["recall"] == 0.5
    assert totals[("Instance_1", "micro")]["precision"] == 0.5 and totals[("Instance_2", "macro")]["precision"] == 1.0
    assert micro["f1"] == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    by_type = {t["type"]: t for t in result[0]["by_type"]}
    assert by_type["add"]["recall"] == 1.0 and by_type["remove"]["recall"] == 0.0
    assert by_type["remove"]["n_visible"] == 0 and by_type["remove"]["recall_visible"] == 1.0  # 0/0 counts as 1


def test_markdown_starts_with_the_command(result):
    doc, md, _, argv = result
    assert md.startswith("Command: `splatkit bench instances ")
    assert doc["command"].startswith(f"splatkit bench instances {argv[2]} --suite {argv[4]}")
    assert "## Totals" in md and "Scene/Instance_2" in md


def test_json_carries_the_parameters_and_provenance(result):
    doc = result[0]
    assert doc["params"] == {"iou": 0.25, "threshold": 0.5, "min_change_opacity": 0.1, "eps_factor": 5.0,
                             "min_points": 10, "visible_fraction": 0.005}
    assert {"git_commit", "git_dirty"} <= doc.keys() and doc["provenance"]["config"] == doc["params"]


def test_library_call_takes_typed_parameters(roots, tmp_path):
    runs, suite = roots
    doc = bi.bench_instances(runs, suite, bi.InstanceScoring(iou=0.99), out=tmp_path / "x.json",
                             instances="Scene/Instance_2")
    assert [r["run"] for r in doc["runs"]] == ["Scene/Instance_2"] and doc["runs"][0]["matched"] == 0
    assert doc["command"] is None and (tmp_path / "x.md").read_text().startswith("# 3D change-instance")
    assert json.loads((tmp_path / "x.json").read_text())["params"]["iou"] == 0.99


def test_figure_is_the_first_view_of_instance_1(result):
    doc, _, fig, _ = result
    assert doc["figure"]["rows"] == [{"scene": "Scene", "view": "test_000",
                                      "grid": doc["figure"]["rows"][0]["grid"]}]
    assert doc["figure"]["rows"][0]["grid"].endswith("Instance_1/grid/test_000.png")
    w, h = Image.open(fig).size
    assert w > 2 * _grid_row(0).shape[1] and h > 2 * GRID_TILE[0]


def test_figure_view_and_errors(roots, tmp_path):
    runs = bi.find_runs(roots[0])
    first = bi.suite_figure(runs, tmp_path / "a.png", view="test_001")
    again = bi.suite_figure(runs, tmp_path / "b.png", view="test_001")
    assert first["rows"][0]["view"] == "test_001"
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()  # deterministic
    with pytest.raises(FileNotFoundError, match="no grid image"):
        bi.suite_figure(runs, tmp_path / "c.png", view="test_009")
    assert again["path"].endswith("b.png")


def test_run_selection_and_missing_truth(roots, tmp_path):
    runs, suite = roots
    assert [n for n, _ in bi.find_runs(runs, exclude="*/Instance_1")] == ["Scene/Instance_2"]
    assert len(bi.find_runs(runs, "Other/*, Scene/Instance_2,Scene/Instance_1")) == 2
    with pytest.raises(FileNotFoundError, match="no <Scene>/<Instance>/change_3dgs.ply"):
        bi.find_runs(runs, "Other/*")
    with pytest.raises(FileNotFoundError, match="no scene.json"):
        bi.scene_json_path(tmp_path, "Scene/Instance_1")
    assert bi.scene_json_path(suite, "Scene/Instance_1").name == "scene.json"
