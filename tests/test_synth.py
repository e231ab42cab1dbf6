"""The synthetic benchmark: exact ground truth, the written COLMAP model, determinism, speed."""

from __future__ import annotations

import json
import time
import zlib
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from matplotlib.path import Path as Polygon
from scipy.spatial import ConvexHull

from splatkit.cameras import Camera
from splatkit.cli import main as cli_main
from splatkit.datasets import load_mask, read_model
from splatkit.datasets.images import to_uint8
from splatkit.datasets.paslcd import load_instance
from splatkit.synth import SUITES, build_scene, change_mask, generate_scene, generate_suite, rebuild_scene
from splatkit.synth.generate import SuiteConfig
from splatkit.synth.lighting import Light, Lighting
from splatkit.synth.render import Tracer, render_image
from splatkit.synth.scene import SceneObject
from splatkit.synth.shapes import Part, _box
from splatkit.synth.textures import Material, Sky


def _object(uid, mesh, transform=None):
    mat = Material("noise", np.full((3, 3), 0.5), seed=uid)
    return SceneObject(
        f"o{uid}", "box", uid, [Part(mesh, mat)], np.eye(4) if transform is None else transform
    )


def _segment_distance(pts, a, b):
    ab = b - a
    s = np.clip(((pts - a) @ ab) / (ab @ ab), 0, 1)
    return np.linalg.norm(pts - (a + s[:, None] * ab), axis=1)


def test_removed_box_mask_is_its_projected_silhouette():
    ground = _object(1, _box(20, 20, 0.1, z=-0.1))
    pose = np.eye(4)
    pose[:3, :3] = Camera.look_at((0, 0, 0), (1, 2, 0.5), width=2, height=2).R  # an arbitrary rotation
    pose[:3, 3] = (0.2, 0.1, 0.6)
    box = _object(2, _box(0.5, 0.3, 0.4, z=-0.2), pose)  # centred on its pose: it floats, fully visible
    cam = Camera.look_at((0.5, -2.5, 1.8), (0.1, 0.2, 0.4), width=96, height=64, fov_x_deg=55)
    mask, before, after = change_mask(Tracer([ground, box], Sky()), Tracer([ground], Sky()), cam)
    assert set(np.unique(before[mask])) == {2} and set(np.unique(after[mask])) == {1}

    # Independent: the convex hull of the projected corners, tested at the pixel centres.
    corners = box.world_meshes()[0].vertices
    uv, z = cam.project(corners)
    assert np.all(z > 0)
    hull = uv[ConvexHull(uv).vertices]
    jj, ii = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    centres = np.column_stack([jj.ravel(), ii.ravel()])
    expected = Polygon(hull).contains_points(centres).reshape(mask.shape)
    assert expected.sum() > 150
    wrong = np.flatnonzero((mask != expected).ravel())
    if len(wrong):  # only pixel centres lying on the silhouette's edge may go either way
        edges = zip(hull, np.roll(hull, -1, axis=0))
        dist = np.min([_segment_distance(centres[wrong], a, b) for a, b in edges], axis=0)
        assert dist.max() < 1e-3, (
            f"{len(wrong)} pixels off the silhouette, up to {dist.max():.3f} px from its edge"
        )


def test_lighting_only_change_gives_empty_mask(tmp_path):
    rng = np.random.default_rng(3)
    scene = build_scene("Tiny", rng, change_types=[])
    cam = Camera.look_at((0.3, -2.0, 1.4), scene.target, width=64, height=36)
    a = Lighting(np.full(3, 0.3), (Light("directional", np.array([0.3, 0.4, -1.0]), np.ones(3)),))
    b = Lighting(np.full(3, 0.1), (Light("point", np.array([-1.0, 0.5, 2.0]), np.array([6.0, 4.0, 2.0])),))
    pre, post = Tracer(scene.pre, scene.sky), Tracer(scene.post, scene.sky)
    img_a, img_b = render_image(pre, a, cam).image, render_image(post, b, cam).image
    assert np.abs(img_a - img_b).mean() > 0.05  # the lighting change is visible ...
    mask, _, _ = change_mask(pre, post, cam)
    assert not mask.any()  # ... and is not change

    config = SuiteConfig(
        ("Tiny",), n_reference=3, n_inference=2, instances=2, size=(48, 27), n_points=50, change_types=()
    )
    with_light_change = generate_scene("Tiny", tmp_path, config)
    meta = json.loads((with_light_change[1] / "scene.json").read_text())
    assert meta["lighting"]["reference"] != meta["lighting"]["inference"]
    for p in (with_light_change[1] / "gt_mask").iterdir():
        assert not load_mask(p).any()


def test_written_model_reprojects_points_onto_their_surfaces(tiny_suite):
    inst = tiny_suite / "Tiny" / "Instance_1"
    rec = pycolmap.Reconstruction(str(inst / "sparse" / "0"))
    cams = {c.name: c for c in read_model(inst / "sparse" / "0").cameras}
    # Rebuild the reference scene exactly as the generator did, to cast rays through the pixels.
    cfg = SUITES["tiny"]
    scene = build_scene(
        "Tiny",
        np.random.default_rng([0, zlib.crc32(b"Tiny")]),
        change_types=list(cfg.change_types),
        n_items=cfg.n_items,
    )
    tracer = Tracer(scene.pre, scene.sky)
    n_obs = 0
    for image in rec.images.values():
        cam = cams[image.name]
        obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
        if not obs:
            continue
        xy = np.array([o[0] for o in obs])
        xyz = np.array([o[1] for o in obs])
        uv, z = cam.project(xyz)
        assert np.abs(uv - xy).max() < 1e-3  # the stored observation is the projection
        d_cam = np.column_stack(
            [(xy[:, 0] - cam.cx) / cam.fx, (xy[:, 1] - cam.cy) / cam.fy, np.ones(len(xy))]
        )
        hit = tracer.cast(np.broadcast_to(cam.center, d_cam.shape), d_cam @ cam.R)
        surface = cam.center + hit["t"][:, None] * (d_cam @ cam.R)
        # The ray through that pixel position lands on the point: right pixel, not occluded.
        assert np.median(np.linalg.norm(surface - xyz, axis=1)) < 2e-3
        assert np.mean(np.linalg.norm(surface - xyz, axis=1) < 1e-2) > 0.98
        n_obs += len(obs)
    assert len(rec.points3D) >= 1000 and n_obs > 3 * len(rec.points3D)


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_cli_tiny_is_fast_deterministic_and_seed_dependent(tiny_suite, tmp_path):
    t0 = time.perf_counter()
    assert cli_main(["synth", "--suite", "tiny", "--out", str(tmp_path / "a"), "--no-progress"]) == 0
    assert time.perf_counter() - t0 < 30  # ~1.5 s on an idle core; loose for loaded CI machines
    same = _files(tmp_path / "a")
    assert same == _files(tiny_suite)  # same seed -> identical bytes
    inst = "Tiny/Instance_1"
    assert len([k for k in same if k.startswith(f"{inst}/images/ref_")]) == 16
    assert len([k for k in same if k.startswith(f"{inst}/gt_mask/test_")]) == 6
    meta = json.loads(same[f"{inst}/scene.json"])
    assert sorted(c["type"] for c in meta["changes"]) == ["add", "recolor", "remove"]
    assert all(0 < f < 0.3 for f in meta["views"].values())

    other = generate_suite("tiny", tmp_path / "b", seed=1, progress=False)
    diff = _files(other)
    assert diff.keys() == same.keys()
    assert diff[f"{inst}/scene.json"] != same[f"{inst}/scene.json"]
    assert diff[f"{inst}/images/ref_000.png"] != same[f"{inst}/images/ref_000.png"]


def test_bad_arguments_raise_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown suite"):
        generate_suite("huge", tmp_path)
    with pytest.raises(ValueError, match="unknown synthetic scene"):
        build_scene("Nowhere", np.random.default_rng(0))
    with pytest.raises(SystemExit):  # argparse rejects the size before anything runs
        cli_main(["synth", "--suite", "tiny", "--out", str(tmp_path), "--size", "2x2"])


def test_a_larger_size_renders_the_same_capture(tiny_suite, tmp_path):
    from splatkit.datasets.colmap import read_model

    small = generate_suite("tiny", tmp_path, size=(64, 36), scenes=["Tiny"], progress=False)
    for inst in ("Tiny/Instance_1",):
        a = {c.name: c for c in read_model(tiny_suite / inst / "sparse" / "0").cameras}
        b = {c.name: c for c in read_model(small / inst / "sparse" / "0").cameras}
        assert a.keys() == b.keys()
        for name, cam in a.items():
            np.testing.assert_allclose(b[name].R, cam.R, atol=1e-12)
            np.testing.assert_allclose(b[name].t, cam.t, atol=1e-12)
            assert b[name].fx == pytest.approx(cam.fx * 64 / cam.width)
        truth = json.loads((tiny_suite / inst / "scene.json").read_text())["changes"]
        assert [c["type"] for c in json.loads((small / inst / "scene.json").read_text())["changes"]] == \
            [c["type"] for c in truth]
    with pytest.raises(ValueError, match="no scene.*Nowhere"):
        generate_suite("tiny", tmp_path, scenes=["Nowhere"])


def test_rebuilt_scene_and_recorded_lighting_reproduce_an_inference_photo(tiny_suite):
    instance = tiny_suite / "Tiny" / "Instance_1"
    scene, meta = rebuild_scene(instance, SUITES["tiny"])
    lighting = Lighting.from_json(meta["lighting"]["inference"])
    assert lighting.to_json() == meta["lighting"]["inference"]
    view = load_instance(instance).inference[0]
    camera, photo = view.camera, view.image() * 255
    again = to_uint8(render_image(Tracer(scene.post, scene.sky), lighting, camera).image).astype(np.float32)
    # Only the lighting's rounding to 4 decimals in scene.json separates the two.
    assert np.abs(again - photo).mean() < 0.5
    # The pre-change scene differs where the changes are.
    before = to_uint8(render_image(Tracer(scene.pre, scene.sky), lighting, camera).image).astype(np.float32)
    assert np.abs(before - photo).max() > 50


def test_rebuild_scene_refuses_another_suite_configuration(tiny_suite):
    with pytest.raises(ValueError, match="suite configuration"):
        rebuild_scene(tiny_suite / "Tiny" / "Instance_1", SUITES["paslcd-like"])
