"""splatkit.notebook outside the kernels: full-mode settings, seeded run caches, the point-cloud figure."""

from __future__ import annotations

import numpy as np
import pytest

from splatkit import notebook as nb


@pytest.fixture(scope="module")
def fake_repo(tmp_path_factory):
    """A checkout-like folder with a one-instance synthetic suite and a suite-benchmark run folder."""
    from dataclasses import replace

    from splatkit.synth.generate import SUITES, generate_scene

    repo = tmp_path_factory.mktemp("repo")
    (repo / "pyproject.toml").write_text("[project]\nname = 'x'\n")
    (repo / "splatkit").mkdir()
    generate_scene("Tiny", repo / "datasets" / "synth-paslcd", replace(SUITES["tiny"], instances=1), seed=0)
    (repo / nb.DEFAULT_SUITE_RUNS).mkdir(parents=True)
    return repo


def test_full_mode_uses_the_suite_benchmark_settings_and_its_runs(fake_repo, tmp_path):
    s = nb.settings("01_paslcd_main_table", env={}, start=fake_repo)
    assert not s.smoke and not s.real and s.downscale == nb.FULL_DOWNSCALE == 2.0
    c = s.config
    assert (c.ref_iterations, c.change_iterations, c.aug_iterations) == nb.FULL_ITERATIONS == (1500, 750, 500)
    assert c.max_gaussians == nb.FULL_MAX_GAUSSIANS == 30000
    assert s.suite_runs == (fake_repo / "runs" / "suite").resolve()
    assert s.figures == fake_repo / "figures"
    other = tmp_path / "elsewhere"
    other.mkdir()
    assert nb.settings("x", env={"SPLATKIT_SUITE_RUNS": str(other)}, start=fake_repo).suite_runs == other.resolve()
    assert nb.settings("x", env={"SPLATKIT_SUITE_RUNS": "none"}, start=fake_repo).suite_runs is None
    with pytest.warns(UserWarning, match="no folder"):
        missing = nb.settings("x", env={"SPLATKIT_SUITE_RUNS": str(tmp_path / "missing")}, start=fake_repo)
    assert missing.suite_runs is None
    smoke = nb.settings("x", env={"SPLATKIT_SMOKE": "1", "SPLATKIT_NOTEBOOK_RUNS": str(tmp_path / "r")},
                        start=fake_repo)
    assert smoke.suite_runs is None and smoke.config.max_gaussians == "auto" and smoke.downscale == 1.0


def test_relative_folders_are_taken_from_the_repository_root(fake_repo, tmp_path, monkeypatch):
    # A notebook kernel runs in notebooks/, so a path typed relative to the checkout must not depend on the cwd.
    (fake_repo / "runs" / "suite_other").mkdir(parents=True, exist_ok=True)
    monkeypatch.chdir(tmp_path)
    s = nb.settings("x", env={"SPLATKIT_SUITE_RUNS": "runs/suite_other", "SPLATKIT_NOTEBOOK_RUNS": "runs/nb"},
                    start=fake_repo)
    assert s.suite_runs == (fake_repo / "runs" / "suite_other").resolve()
    assert s.runs == (fake_repo / "runs" / "nb" / "full").resolve()


def test_seeded_cache_shares_files_but_a_rewritten_stage_leaves_the_source_alone(tmp_path):
    from splatkit.change.cache import save_array

    src, dst = tmp_path / "bench" / "Scene" / "Instance_1", tmp_path / "nb" / "Scene" / "Instance_1"
    (src / "cache").mkdir(parents=True)
    np.save(src / "cache" / "rendered_inference.npy", np.zeros(3))
    (src / "cache" / "candidates.json").write_text('{"key": "k"}')
    (src / "cache" / "half.tmp.npy").write_text("interrupted write")
    assert not nb.seed_cache(tmp_path / "no_run", dst)
    assert nb.seed_cache(src, dst) and nb.seed_cache(src, dst)  # the second call keeps the seeded cache
    assert sorted(p.name for p in (dst / "cache").iterdir()) == ["candidates.json", "rendered_inference.npy"]
    assert (dst / "cache" / "candidates.json").read_text() == '{"key": "k"}'
    save_array(dst / "cache" / "rendered_inference.npy", np.ones(3))
    assert np.array_equal(np.load(dst / "cache" / "rendered_inference.npy"), np.ones(3))
    assert np.array_equal(np.load(src / "cache" / "rendered_inference.npy"), np.zeros(3))
    assert not list((dst.parent).glob(".cache.seeding"))


def test_box_edges_are_the_twelve_edges_of_the_box():
    angle = np.deg2rad(30)
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    extent, centre = np.array([1.0, 2.0, 3.0]), np.array([0.5, -1.0, 2.0])
    edges = nb.box_edges(centre, rot, extent)
    assert edges.shape == (12, 2, 3)
    lengths = np.sort(np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1))
    assert np.allclose(lengths, np.repeat(extent, 4))
    local = (edges.reshape(-1, 3) - centre) @ rot  # every end point is a corner: |local| = extent / 2
    assert np.allclose(np.abs(local), extent / 2)


def test_pointcloud_figure_reads_the_exported_files(tmp_path):
    import matplotlib

    matplotlib.use("agg")
    import open3d as o3d

    from splatkit.change_instances import ChangeInstance
    from splatkit.export import export_instances

    rng = np.random.default_rng(0)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.normal(size=(500, 3))))
    cloud.colors = o3d.utility.Vector3dVector(rng.uniform(size=(500, 3)))
    o3d.io.write_point_cloud(str(tmp_path / "points.ply"), cloud)
    inst = ChangeInstance(0, np.zeros(3), np.zeros(3), np.ones(3), np.eye(3), 1.0, 0.9, 10)
    export_instances([inst], tmp_path / "instances.json", tmp_path / "boxes.ply")
    truth = [{"center": np.ones(3), "extent": np.ones(3), "rotation": np.eye(3)}]
    fig = nb.pointcloud_figure(tmp_path / "points.ply", tmp_path / "boxes.ply", truth, views=((90, -90),),
                               max_points=200)
    (ax,) = fig.axes
    assert len(ax.lines) == 12 + 12  # the exported box and the true box
    assert len(ax.collections[0].get_offsets()) == 200
