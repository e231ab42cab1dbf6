"""Exports for 3D viewers: splat / heatmap / point-cloud round trips, change instances and their scores."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from splatkit import change_instances as ci
from splatkit import export as ex
from splatkit.cli import main
from splatkit.gaussians import SH_C0, Gaussians, logit, rgb_to_sh

BOX_CENTER = np.array([0.5, 0.4, 0.3])
BOX_EXTENT = np.array([0.4, 0.3, 0.2])


def _gaussians(points: np.ndarray, change: np.ndarray, *, sh_degree: int = 0, seed: int = 0) -> Gaussians:
    """Gaussians at ``points`` with change value ``change`` (N,), α̃ = 0.8, random colours / SH / rotations."""
    rng = np.random.default_rng(seed)
    n = len(points)
    f32 = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    return Gaussians(
        means=f32(points), log_scales=f32(np.full((n, 3), np.log(0.01))), quats=f32(rng.normal(size=(n, 4))),
        opacity_logits=f32(rng.normal(size=n)), sh_dc=f32(rng.normal(size=(n, 3))),
        sh_rest=f32(rng.normal(size=(n, (sh_degree + 1) ** 2 - 1, 3))),
        change=f32(rgb_to_sh(np.asarray(change, np.float64))[:, None]),
        change_opacity_logits=f32(np.full(n, logit(0.8))),
    )


def _scene(n_background: int = 1800, clusters=((BOX_CENTER, BOX_EXTENT),), per_cluster: int = 200, **kw):
    """Uniform unchanged Gaussians in [-2, 2]³ plus ``per_cluster`` Gaussians with c̃ = 1 in each box."""
    rng = np.random.default_rng(1)
    parts = [rng.uniform(-2, 2, size=(n_background, 3))]
    parts += [c + (rng.uniform(size=(per_cluster, 3)) - 0.5) * e for c, e in clusters]
    change = np.r_[np.zeros(n_background), np.ones(per_cluster * len(clusters))]
    return _gaussians(np.concatenate(parts), change, **kw)


def _true_box(center=BOX_CENTER, extent=BOX_EXTENT) -> dict:
    return {"center": np.asarray(center), "extent": np.asarray(extent), "rotation": np.eye(3)}


def _assert_no_temp_files(folder) -> None:
    assert not [p.name for p in folder.iterdir() if p.name.startswith(".") or p.name.endswith(".tmp")]


# --------------------------------------------------------------------------- values
def test_change_values_decode_dc_and_clamp():
    g = _gaussians(np.zeros((4, 3)), np.array([0.0, 0.25, 1.0, -0.5]))
    np.testing.assert_allclose(ci.change_values(g), [0.0, 0.25, 1.0, 0.0], atol=1e-6)
    assert ci.change_values(g).dtype == np.float32 and ci.change_values(g).min() >= 0


def test_model_without_change_channels_is_a_clear_error(tmp_path):
    g = Gaussians.from_points(np.random.default_rng(0).uniform(size=(50, 3)), sh_degree=1)
    ex.export_splat(g, tmp_path / "plain.ply")  # a plain model still exports as a splat
    assert not Gaussians.load_ply(tmp_path / "plain.ply").has_change
    for call in (lambda: ex.export_heatmap_splat(g, tmp_path / "h.ply"),
                 lambda: ex.export_pointcloud(g, tmp_path / "p.ply"),
                 lambda: ci.change_instances(g)):
        with pytest.raises(ValueError, match="no change channels"):
            call()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain.ply"]


# --------------------------------------------------------------------------- splats
def test_splat_round_trip_is_bit_exact(tmp_path):
    g = _scene(n_background=300, per_cluster=50, sh_degree=3)
    path = ex.export_splat(g, tmp_path / "out" / "model.ply")
    back = Gaussians.load_ply(path)
    for name, value in g.tensors().items():
        assert torch.equal(getattr(back, name), value), name
    _assert_no_temp_files(path.parent)


def test_heatmap_splat_colours_are_the_colour_map_of_the_change(tmp_path):
    g = _gaussians(np.random.default_rng(2).uniform(size=(64, 3)), np.linspace(0, 1, 64), sh_degree=2)
    path = ex.export_heatmap_splat(g, tmp_path / "heat.ply", cmap="viridis", threshold=0.5, dim=0.25)
    h = Gaussians.load_ply(path)
    import matplotlib

    expected = matplotlib.colormaps["viridis"](ci.change_values(g).astype(np.float64))[:, :3]
    np.testing.assert_allclose((SH_C0 * h.sh_dc + 0.5).numpy(), expected, atol=2e-6)
    assert h.sh_rest.shape == g.sh_rest.shape and not h.sh_rest.any()
    changed = torch.from_numpy(ci.change_values(g) >= 0.5)
    assert 0 < changed.sum() < len(g)
    assert torch.equal(h.opacity_logits[changed], g.change_opacity_logits[changed])
    torch.testing.assert_close(h.opacities[~changed], 0.25 * g.opacities[~changed], atol=1e-6, rtol=1e-5)
    for name in ("means", "log_scales", "quats", "change", "change_opacity_logits"):
        assert torch.equal(getattr(h, name), getattr(g, name)), name


def test_heatmap_unknown_cmap_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="unknown colour map 'nope'"):
        ex.export_heatmap_splat(_scene(100, per_cluster=10), tmp_path / "h.ply", cmap="nope")


# --------------------------------------------------------------------------- point cloud
def test_pointcloud_round_trip_through_open3d(tmp_path):
    import open3d as o3d

    g = _scene()
    path = ex.export_pointcloud(g, tmp_path / "points.ply", cmap="inferno")
    assert b"binary_little_endian" in path.read_bytes()[:200]
    pcd = o3d.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(np.asarray(pcd.points), g.means.numpy().astype(np.float64))
    expected = ex.colormap_rgb(ci.change_values(g), "inferno")
    np.testing.assert_allclose(np.asarray(pcd.colors), expected, atol=0.5 / 255 + 1e-6)

    only = o3d.io.read_point_cloud(str(ex.export_pointcloud(g, tmp_path / "changed.ply", threshold=0.5)))
    assert len(only.points) == 200
    assert np.all(np.abs(np.asarray(only.points) - BOX_CENTER) <= BOX_EXTENT / 2 + 1e-6)
    _assert_no_temp_files(tmp_path)


def test_pointcloud_with_nothing_to_write_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match=r"no Gaussian has change >= 2.0 \(max 1"):
        ex.export_pointcloud(_scene(), tmp_path / "p.ply", threshold=2.0)
    with pytest.raises(ValueError, match="no Gaussians"):
        ex.export_pointcloud(Gaussians.empty(0).with_change(), tmp_path / "p.ply")
    with pytest.raises(ValueError, match="could not write"):  # failed writes leave nothing behind
        ex.export_pointcloud(_scene(), tmp_path / "p.txt")
    assert not list(tmp_path.iterdir())


# --------------------------------------------------------------------------- instances
def test_known_changed_cluster_yields_one_matching_instance():
    g = _scene()
    instances = ci.change_instances(g)
    assert len(instances) == 1
    inst = instances[0]
    assert inst.n_gaussians == 200 and inst.mean_change == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(inst.centroid, BOX_CENTER, atol=0.03)
    assert np.allclose(inst.obb_rotation.T @ inst.obb_rotation, np.eye(3), atol=1e-6)
    assert inst.volume == pytest.approx(np.prod(inst.obb_extent))
    assert ci.box_iou({"center": inst.obb_center, "extent": inst.obb_extent, "rotation": inst.obb_rotation},
                      _true_box()) >= 0.5
    scores = ci.match_instances(instances, [_true_box()])
    assert scores["precision"] == scores["recall"] == scores["f1"] == 1.0
    assert scores["matches"][0]["instance"] == 0 and scores["matches"][0]["true"] == 0


def test_two_clusters_are_separated_and_scored():
    far = (np.array([-1.2, -1.0, 0.5]), np.array([0.3, 0.3, 0.3]))
    instances = ci.change_instances(_scene(clusters=((BOX_CENTER, BOX_EXTENT), far), per_cluster=150))
    assert [i.n_gaussians for i in instances] == [150, 150]
    scores = ci.match_instances(instances, [_true_box(), _true_box(center=[1.5, 1.5, -1.5])])
    assert scores["precision"] == 0.5 and scores["recall"] == 0.5
    assert ci.match_instances(instances, [_true_box()])["precision"] == 0.5
    assert ci.match_instances(instances, [_true_box(*far), _true_box()])["recall"] == 1.0


def test_changeless_and_empty_models_give_no_instances(tmp_path):
    import open3d as o3d

    quiet = _gaussians(np.random.default_rng(0).uniform(size=(500, 3)), np.zeros(500))
    assert ci.change_instances(quiet) == []
    assert ci.change_instances(Gaussians.empty(0).with_change()) == []
    assert ci.change_instances(_scene(per_cluster=5)) == []  # fewer changed Gaussians than min_points
    ex.export_instances([], tmp_path / "i.json", tmp_path / "i_boxes.ply")
    assert json.loads((tmp_path / "i.json").read_text())["instances"] == []
    assert len(o3d.io.read_line_set(str(tmp_path / "i_boxes.ply")).lines) == 0
    scores = ci.match_instances([], [_true_box()])
    assert (scores["precision"], scores["recall"], scores["f1"]) == (1.0, 0.0, 0.0)


def test_flat_change_gets_a_box_with_volume():
    """A decal-like change (Gaussians on a plane) has a volume: boxes are padded by the Gaussians' size."""
    g = _scene(clusters=((BOX_CENTER, np.array([0.4, 0.3, 0.0])),))
    (inst,) = ci.change_instances(g)
    assert inst.volume > 0 and inst.obb_extent.min() == pytest.approx(0.02, rel=1e-3)  # 2 x sigma of 0.01
    assert ci.match_instances([inst], [_true_box(extent=[0.4, 0.3, 0.02])])["recall"] == 1.0


def test_low_change_opacity_gaussians_are_not_changed():
    g = _scene()
    g.change_opacity_logits[:] = logit(0.05)
    assert ci.change_instances(g) == []
    assert len(ci.change_instances(g, min_change_opacity=0.01)) == 1


def test_export_instances_json_and_line_set(tmp_path):
    import open3d as o3d

    far = (np.array([-1.2, -1.0, 0.5]), np.array([0.3, 0.3, 0.3]))
    instances = ci.change_instances(_scene(clusters=((BOX_CENTER, BOX_EXTENT), far), per_cluster=150))
    ex.export_instances(instances, tmp_path / "inst.json", tmp_path / "inst_boxes.ply",
                        meta={"threshold": 0.5})
    doc = json.loads((tmp_path / "inst.json").read_text())
    assert doc["threshold"] == 0.5 and len(doc["instances"]) == 2
    assert set(doc["instances"][0]) == {"id", "centroid", "obb_center", "obb_extent", "obb_rotation",
                                        "volume", "mean_change", "n_gaussians"}
    np.testing.assert_allclose(doc["instances"][1]["obb_center"], instances[1].obb_center)
    lines = o3d.io.read_line_set(str(tmp_path / "inst_boxes.ply"))
    assert len(lines.lines) == 24 and len(lines.points) == 16
    corners = np.asarray(lines.points)[:8]
    local = (corners - instances[0].obb_center) @ instances[0].obb_rotation
    np.testing.assert_allclose(np.abs(local), np.broadcast_to(instances[0].obb_extent / 2, (8, 3)), atol=1e-9)
    _assert_no_temp_files(tmp_path)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 30])
@pytest.mark.parametrize("shape", ["volume", "plane", "line"])
def test_oriented_box_encloses_degenerate_sets(n, shape):
    rng = np.random.default_rng(n)
    points = rng.uniform(size=(n, 3))
    if shape != "volume":
        points[:, 2] = 0.3
    if shape == "line":
        points[:, 1] = 0.7
    center, rot, extent = ci.oriented_box(points, pad=0.01)
    assert np.all(np.isfinite(extent)) and np.all(extent >= 0.02 - 1e-9)
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-6)
    local = (points - center) @ rot
    assert np.all(np.abs(local) <= extent / 2 + 1e-6)


def test_box_iou():
    a = _true_box([0, 0, 0], [1, 1, 1])
    assert ci.box_iou(a, a) == pytest.approx(1.0)
    assert ci.box_iou(a, _true_box([0.5, 0, 0], [1, 1, 1])) == pytest.approx(1 / 3)
    assert ci.box_iou(a, _true_box([2, 0, 0], [1, 1, 1])) == 0.0
    assert ci.box_iou(a, _true_box([0, 0, 0], [1, 1, 0])) == 0.0
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    rotated = {**a, "rotation": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}
    # square vs the same square turned 45°: overlap is the regular octagon, 2(√2 - 1) of the area
    octagon = 2 * (np.sqrt(2) - 1)
    assert ci.box_iou(a, rotated, samples=64) == pytest.approx(octagon / (2 - octagon), abs=0.01)


# --------------------------------------------------------------------------- true boxes
def test_true_change_boxes_from_scene_json(tmp_path):
    b1, b2 = [[0, 0, 0], [1, 2, 3]], [[2, 2, 0], [3, 3, 1]]
    scene = {"changes": [
        {"type": "add", "object": "cup", "box_pre": None, "box_post": b1},
        {"type": "move", "object": "box", "box_pre": b1, "box_post": b2},
        {"type": "recolor", "object": "ball", "box_pre": b2, "box_post": b2},
    ]}
    (tmp_path / "scene.json").write_text(json.dumps(scene))
    boxes = ci.true_change_boxes(tmp_path)
    assert [(b["type"], b["state"]) for b in boxes] == [("add", "post"), ("move", "pre"), ("move", "post"),
                                                        ("recolor", "both")]
    np.testing.assert_allclose(boxes[0]["center"], [0.5, 1, 1.5])
    np.testing.assert_allclose(boxes[0]["extent"], [1, 2, 3])
    with pytest.raises(FileNotFoundError, match="no scene.json"):
        ci.true_change_boxes(tmp_path / "missing")


def test_true_change_boxes_reads_the_synthetic_suite(tiny_suite):
    path = tiny_suite / "Tiny" / "Instance_1" / "scene.json"
    changes = json.loads(path.read_text())["changes"]
    boxes = ci.true_change_boxes(path)
    assert len(changes) <= len(boxes) <= 2 * len(changes)
    assert all(np.all(b["extent"] > 0) for b in boxes)


# --------------------------------------------------------------------------- CLI
def test_cli_exports_every_format(tmp_path, capsys):
    run = tmp_path / "run"
    _scene().save_ply(run / "change_3dgs.ply")
    box = [(BOX_CENTER - BOX_EXTENT / 2).tolist(), (BOX_CENTER + BOX_EXTENT / 2).tolist()]
    truth = {"changes": [{"type": "add", "object": "box", "box_pre": None, "box_post": box}]}
    (tmp_path / "scene.json").write_text(json.dumps(truth))
    for fmt in ("splat", "heatmap-splat", "pointcloud"):
        assert main(["export", str(run), "--format", fmt]) == 0
    assert main(["export", str(run), "--format", "instances", "--truth", str(tmp_path / "scene.json")]) == 0
    exports = run / "exports"
    assert sorted(p.name for p in exports.iterdir()) == [
        "change_3dgs_heatmap.ply", "change_3dgs_instances.json", "change_3dgs_instances_boxes.ply",
        "change_3dgs_points.ply", "change_3dgs_splat.ply"]
    doc = json.loads((exports / "change_3dgs_instances.json").read_text())
    assert len(doc["instances"]) == 1 and doc["truth"]["precision"] == doc["truth"]["recall"] == 1.0
    assert doc["eps"] > 0
    assert "precision 1.000, recall 1.000" in capsys.readouterr().out

    out = tmp_path / "mine.ply"
    assert main(["export", str(run / "change_3dgs.ply"), "--format", "pointcloud", "--threshold", "0.5",
                 "--cmap", "viridis", "--out", str(out)]) == 0
    assert out.is_file()


def test_cli_errors_are_clear(tmp_path, capsys):
    assert main(["export", str(tmp_path), "--format", "splat"]) == 1
    assert "without change_3dgs.ply" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "nope.ply"), "--format", "splat"]) == 1
    assert "no such run folder or PLY file" in capsys.readouterr().err
    plain = Gaussians.from_points(np.random.default_rng(0).uniform(size=(20, 3)))
    plain.save_ply(tmp_path / "change_3dgs.ply")
    assert main(["export", str(tmp_path), "--format", "heatmap-splat"]) == 1
    assert "no change channels" in capsys.readouterr().err
    model = str(tmp_path / "change_3dgs.ply")
    assert main(["export", str(tmp_path), "--format", "splat", "--out", model]) == 1
    assert "would overwrite" in capsys.readouterr().err
    assert main(["export", str(tmp_path), "--format", "instances", "--out", str(tmp_path / "x.ply")]) == 1
    assert "use a .json name" in capsys.readouterr().err


def test_cli_help_lists_formats(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["export", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert all(fmt in text for fmt in ("splat", "heatmap-splat", "pointcloud", "instances", "--truth"))
