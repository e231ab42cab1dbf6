"""pycolmap SfM: raw folders -> PASLCD instance, checked against the synthetic suite's true poses."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from splatkit.cameras import Camera, camera_extent
from splatkit.cli import main
from splatkit.datasets.colmap import read_model
from splatkit.datasets.paslcd import load_instance
from splatkit.sfm import align_to_reference, instance_names, register

# SIFT needs more pixels than the 128x72 default tiny suite has: at that size one reference view
# shares < 6 matches with the others and the reference cannot be reconstructed whole. 256x144 is
# the same scene and cameras, rendered at twice the resolution.
SIZE = (256, 144)


def _noise_images(folder: Path, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    for i in range(n):
        img = rng.integers(0, 256, (SIZE[1] // 4, SIZE[0] // 4, 3), dtype=np.uint8)
        Image.fromarray(img).resize(SIZE, Image.Resampling.BICUBIC).save(folder / f"noise_{i}.png")


@pytest.fixture(scope="module")
def raw_capture(tmp_path_factory):
    """Tiny instance split into raw folders: ``(instance_dir, ref_dir, inf_dir)``.

    One inference image is downscaled to 240x135, as from a second phone: per-image cameras must cope.
    """
    from splatkit.synth import generate_suite

    root = generate_suite("tiny", tmp_path_factory.mktemp("sfm_suite"), seed=0, size=SIZE, progress=False)
    inst = next(root.glob("*/Instance_1"))
    raw = tmp_path_factory.mktemp("sfm_raw")
    (raw / "ref").mkdir()
    (raw / "inf").mkdir()
    for p in sorted((inst / "images").iterdir()):
        shutil.copy(p, raw / ("inf" if "test" in p.name else "ref") / p.name)
    odd = sorted((raw / "inf").iterdir())[3]
    Image.open(odd).resize((240, 135), Image.Resampling.LANCZOS).save(odd)
    (raw / "ref" / "notes.txt").write_text("not an image: ignored")
    return inst, raw / "ref", raw / "inf"


@pytest.fixture(scope="module")
def registered(raw_capture, tmp_path_factory):
    """The instance written by ``splatkit register`` (through the CLI)."""
    _, ref, inf = raw_capture
    out = tmp_path_factory.mktemp("sfm_out") / "Instance_1"
    rc = main(
        [
            "register",
            "--ref-images",
            str(ref),
            "--inf-images",
            str(inf),
            "--out",
            str(out),
            "--threads",
            "2",
            "--no-progress",
        ]
    )
    assert rc == 0
    return out


def _pose_errors(instance_dir: Path, registered_dir: Path) -> tuple[float, float]:
    """Median rotation error (deg) and median centre error (fraction of the extent) after Sim(3) alignment."""
    truth = read_model(instance_dir / "sparse" / "0").cameras
    est = read_model(registered_dir / "sparse" / "0").cameras
    assert sorted(c.name for c in est) == sorted(c.name for c in truth)
    _, _, _, errors = align_to_reference(est, truth)
    rot = np.median([e["rotation_deg"] for e in errors.values()])
    return rot, np.median([e["center"] for e in errors.values()]) / camera_extent(truth)


def test_all_images_register_and_poses_match_truth(raw_capture, registered):
    inst, _, _ = raw_capture
    report = json.loads((registered / "registration.json").read_text())
    assert report["unregistered"] == []
    assert all(
        r["registered"] and r["n_inliers"] >= 30 and r["reprojection_error"] < 1.0 for r in report["images"]
    )
    assert report["reference_drift"] < 1e-9  # the inference images did not move the reference
    rot, centre = _pose_errors(inst, registered)
    assert rot < 1.0, f"median rotation error {rot:.2f} deg"
    assert centre < 0.02, f"median centre error {100 * centre:.2f}% of the extent"


# Pose accuracy is asserted for the incremental mapper only: on this 22-image capture the global mapper's
# model changes from run to run (sometimes wrong by degrees), which is why it is not the default
# (docs/DESIGN.md, "What the diagnostics taught"). Every mapper must still run end to end.
@pytest.mark.parametrize("mapper", ["incremental", "global", "auto"])
def test_each_mapper_runs_end_to_end(raw_capture, tmp_path, mapper):
    inst, ref, inf = raw_capture
    register(ref, inf, tmp_path / "out", mapper=mapper, progress=False, num_threads=2)
    mapping = json.loads((tmp_path / "out" / "registration.json").read_text())["reference_mapping"]
    tried = {"incremental", "global"} if mapper == "auto" else {mapper}
    assert tried | {"chosen"} <= set(mapping) and mapping["chosen"] in tried
    if mapper == "auto":
        assert mapping["disagreement_deg"] >= 0
    with pytest.warns(UserWarning, match="no gt mask"):
        registered = load_instance(tmp_path / "out", skip_unposed=True)
    assert len(registered.reference) >= 8 and len(registered.inference) >= 1 and len(registered.points) > 100
    if mapper == "incremental":
        rot, centre = _pose_errors(inst, tmp_path / "out")
        assert rot < 1.0 and centre < 0.02, f"{mapper}: {rot:.2f} deg, {100 * centre:.2f}% of the extent"


@pytest.fixture(scope="module")
def same_camera_folders(tmp_path_factory):
    """Plain photo folders of one camera (one size, no EXIF, no poses): ``(ref_dir, inf_dir)``."""
    from splatkit.synth import generate_suite

    root = generate_suite("tiny", tmp_path_factory.mktemp("raw_suite"), seed=0, size=SIZE, progress=False)
    inst = next(root.glob("*/Instance_1"))
    raw = tmp_path_factory.mktemp("raw_photos")
    for sub in ("before", "after"):
        (raw / sub).mkdir()
    for i, p in enumerate(sorted((inst / "images").iterdir())):
        # Plain names: nothing in them says which capture a photo belongs to.
        dest = raw / ("after" if "test" in p.name else "before") / f"IMG_{i:04d}{p.suffix}"
        shutil.copy(p, dest)
    return raw / "before", raw / "after"


@pytest.mark.filterwarnings("ignore:.*no gt mask")
def test_detect_on_raw_photo_folders_at_the_default_registration(same_camera_folders, tmp_path):
    import splatkit
    from splatkit.change import DetectConfig

    ref, inf = same_camera_folders
    config = DetectConfig(ref_iterations=60, change_iterations=30, aug_iterations=20, feature_size=224,
                          registration=splatkit.RegistrationConfig(threads=2))
    result = splatkit.detect(ref, inf, out=tmp_path / "run", config=config, progress=False)
    n_inf = len(list(inf.iterdir()))
    assert result.instance.root == tmp_path / "run" / "instance"
    assert len({v.camera.size for v in result.instance.inference}) == 1  # one camera: one undistorted size
    assert result.maps.binary.shape[0] == len(result.instance.inference) == n_inf
    assert set(np.unique(result.maps.binary)) <= {0.0, 1.0}
    assert result.metrics is None  # raw photos come without ground truth
    assert len(list((tmp_path / "run" / "masks" / "binary").glob("*.png"))) == n_inf
    assert (tmp_path / "run" / "change_3dgs.ply").is_file()
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["config"]["registration"]["camera_sharing"] \
        == "auto"


@pytest.mark.filterwarnings("ignore:.*no gt mask")
def test_detect_rejects_mixed_sizes_before_training(raw_capture, tmp_path):
    """One inference photo from another camera (another size) is named before any training starts."""
    import splatkit
    from splatkit.change import DetectConfig
    from splatkit.errors import InputError

    _, ref, inf = raw_capture
    with pytest.raises(InputError, match="inference images have 2 sizes"):
        splatkit.detect(ref, inf, out=tmp_path / "run", progress=False,
                        config=DetectConfig(registration=splatkit.RegistrationConfig(threads=2)))
    assert not (tmp_path / "run" / "cache" / "reference.ply").exists()


def test_model_rank_prefers_more_images_then_the_global_model():
    from splatkit.sfm.stages import _model_rank

    class Model:
        def __init__(self, n):
            self.n = n

        def num_reg_images(self):
            return self.n

    assert _model_rank("incremental", Model(40)) < _model_rank("global", Model(39))
    assert _model_rank("global", Model(40)) < _model_rank("incremental", Model(40))


def test_disagreement_of_two_models_is_their_rotation_difference():
    from types import SimpleNamespace

    from splatkit.cameras import Camera
    from splatkit.sfm.stages import _disagreement_deg

    def model(tilt_deg):
        """A fake reconstruction: 8 cameras on a circle, each turned by ``tilt_deg`` about its optical axis."""
        c = np.cos(np.deg2rad(tilt_deg)), np.sin(np.deg2rad(tilt_deg))
        roll = np.array([[c[0], -c[1], 0], [c[1], c[0], 0], [0, 0, 1]])
        images, cameras = {}, {1: SimpleNamespace(width=64, height=48,
                                                  calibration_matrix=lambda: np.array([[50, 0, 32], [0, 50, 24],
                                                                                       [0, 0, 1.0]]))}
        for i, a in enumerate(np.linspace(0, 2 * np.pi, 8, endpoint=False)):
            cam = Camera.look_at([3 * np.cos(a), 3 * np.sin(a), 1.0], [0, 0, 0], width=64, height=48)
            R = roll @ cam.R
            pose = SimpleNamespace(rotation=SimpleNamespace(matrix=lambda R=R: R), translation=-R @ cam.center)
            images[i] = SimpleNamespace(name=f"ref_{i}.png", has_pose=True, camera_id=1,
                                        cam_from_world=lambda pose=pose: pose)
        return SimpleNamespace(images=images, cameras=cameras)

    assert _disagreement_deg(model(0.0), model(0.0)) == pytest.approx(0.0, abs=1e-6)
    assert _disagreement_deg(model(0.0), model(2.0)) == pytest.approx(2.0, abs=1e-6)
    partial = model(30.0)
    partial.images = {i: partial.images[i] for i in range(3)}
    assert _disagreement_deg(model(0.0), partial) == pytest.approx(30.0, abs=1e-6)
    assert _disagreement_deg(model(0.0), partial, min_shared=4) is None  # a fragment is not compared


def test_unknown_mapper_fails_before_any_work(raw_capture, tmp_path):
    _, ref, inf = raw_capture
    with pytest.raises(ValueError, match="unknown mapper 'sparse'.*auto, incremental, global"):
        register(ref, inf, tmp_path / "out", mapper="sparse", progress=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.filterwarnings("ignore:.*no gt mask")
def test_registered_instance_starts_from_interpolated_points_near_the_truth(raw_capture, registered):
    from scipy.spatial import cKDTree

    from splatkit.change import DetectConfig
    from splatkit.init_points import interpolated_points

    inst, _, _ = raw_capture
    sfm, truth = load_instance(registered), load_instance(inst)
    assert DetectConfig(init_points="auto").resolved(sfm).init_points == "interpolated"
    assert DetectConfig(init_points="auto").resolved(truth).init_points == "sparse"
    assert DetectConfig().resolved(truth).init_points == "interpolated"
    views = sfm.reference
    new, _ = interpolated_points(sfm.points, [v.camera for v in views], [v.image() for v in views])
    assert len(new) > len(sfm.points)
    scale, R, t, _ = align_to_reference(sfm.cameras, truth.cameras)
    extent = camera_extent(truth.cameras)
    tree = cKDTree(truth.points)  # the generator's surface samples
    gap_new = np.median(tree.query(scale * new @ R.T + t)[0]) / extent
    gap_sfm = np.median(tree.query(scale * sfm.points @ R.T + t)[0]) / extent
    # As close to the true surfaces as SfM's own triangulated points.
    assert gap_new < 1.5 * gap_sfm, (gap_new, gap_sfm)


def test_output_is_a_paslcd_instance(registered):
    with pytest.warns(UserWarning, match="no gt mask"):  # raw photos come without ground truth
        instance = load_instance(registered)
    assert len(instance.reference) == 16 and len(instance.inference) == 6
    assert all("test" in v.name for v in instance.inference)
    assert all(
        v.camera.size == Image.open(v.image_path).size for v in instance.reference + instance.inference
    )
    assert len(instance.points) > 100
    assert not list(registered.parent.glob(".*"))  # no temp folders left behind


def test_inference_sharing_no_view_fails_clearly(raw_capture, tmp_path):
    _, ref, _ = raw_capture
    _noise_images(tmp_path / "inf", 3, seed=1)
    with pytest.raises(ValueError, match="none of the 3 inference images could be registered"):
        register(ref, tmp_path / "inf", tmp_path / "out", progress=False, num_threads=2)
    assert not (tmp_path / "out").exists()
    assert not list(tmp_path.glob(".out*"))


def test_reference_that_does_not_reconstruct(tmp_path):
    _noise_images(tmp_path / "ref", 3, seed=2)
    _noise_images(tmp_path / "inf", 1, seed=3)
    with pytest.raises(ValueError, match="reference images do not reconstruct"):
        register(
            tmp_path / "ref",
            tmp_path / "inf",
            tmp_path / "out",
            progress=False,
            num_threads=2,
            mapper_tries=1,
        )


def test_one_reference_image(tmp_path):
    _noise_images(tmp_path / "ref", 1, seed=0)
    _noise_images(tmp_path / "inf", 1, seed=1)
    with pytest.raises(ValueError, match="has 1 image.*at least 2"):
        register(tmp_path / "ref", tmp_path / "inf", tmp_path / "out", progress=False)


def test_unreadable_image_is_named(tmp_path):
    _noise_images(tmp_path / "ref", 2, seed=0)
    _noise_images(tmp_path / "inf", 1, seed=1)
    (tmp_path / "ref" / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    with pytest.raises(ValueError, match="broken.jpg"):
        register(tmp_path / "ref", tmp_path / "inf", tmp_path / "out", progress=False)


def test_mixed_sizes_need_one_camera_per_image(tmp_path):
    _noise_images(tmp_path / "ref", 2, seed=0)
    _noise_images(tmp_path / "inf", 1, seed=1)
    Image.new("RGB", (100, 80)).save(tmp_path / "ref" / "small.png")
    with pytest.raises(ValueError, match="camera_sharing='auto'"):
        register(tmp_path / "ref", tmp_path / "inf", tmp_path / "out", progress=False, camera_sharing="single")


def test_missing_folder_and_existing_output_via_cli(tmp_path, capsys):
    assert (
        main(
            [
                "register",
                "--ref-images",
                str(tmp_path / "nope"),
                "--inf-images",
                str(tmp_path),
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 1
    )
    assert "reference image folder not found" in capsys.readouterr().err
    (tmp_path / "o").mkdir()
    assert (
        main(
            [
                "register",
                "--ref-images",
                str(tmp_path),
                "--inf-images",
                str(tmp_path),
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 1
    )
    assert "--overwrite" in capsys.readouterr().err


def test_instance_names():
    ref = [Path("r/a.jpg"), Path("r/Test_b.jpg"), Path("r/tst_b.jpg")]
    inf = [Path("i/a.jpg"), Path("i/test_c.png")]
    names = instance_names(ref, inf)
    assert [names[p] for p in ref] == ["a.jpg", "tst_b.jpg", "tst_b_2.jpg"]
    assert [names[p] for p in inf] == ["test_a.jpg", "test_c.png"]


def test_align_to_reference_recovers_a_similarity():
    rng = np.random.default_rng(0)
    truth = [
        Camera.look_at(rng.normal(size=3) * 2, np.zeros(3), width=64, height=48, name=f"c{i}")
        for i in range(6)
    ]
    # Estimated frame: x_est = s_e R_e x_true + t_e, so the alignment must find the inverse.
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R_e = q * np.sign(np.linalg.det(q))
    s_e, t_e = 0.3, np.array([1.0, -2.0, 0.5])
    est = [
        Camera(c.fx, c.fy, c.cx, c.cy, c.width, c.height, c.R @ R_e.T, s_e * c.t - c.R @ R_e.T @ t_e, c.name)
        for c in truth
    ]
    scale, R, t, errors = align_to_reference(est, truth)
    assert scale == pytest.approx(1 / s_e)
    assert max(e["rotation_deg"] for e in errors.values()) < 1e-6
    assert max(e["center"] for e in errors.values()) < 1e-9


def test_registration_report_writes_non_finite_metrics_as_null(tmp_path):
    """A NaN metric (an image or model without one) is JSON null, not a crash of the strict writer."""
    import json

    from splatkit.sfm.report import _write_report

    path = tmp_path / "report.json"
    _write_report(path, [], 10, 0, {"median_deg": float("nan")}, {"map": 1.0},
                  reference_mapping=[{"disagreement_deg": float("inf"), "ok": 1.5}])
    doc = json.loads(path.read_text())
    assert doc["reference_drift"] == {"median_deg": None}
    assert doc["reference_mapping"] == [{"disagreement_deg": None, "ok": 1.5}]


def test_a_model_or_image_without_3d_points_has_no_reprojection_error():
    """None, not NaN: a mean over no correspondences does not exist."""
    from types import SimpleNamespace

    from splatkit.sfm.stages import _image_stats, _model_summary

    empty = SimpleNamespace(num_points3D=lambda: 0, num_reg_images=lambda: 4,
                            compute_mean_reprojection_error=lambda: float("nan"))
    assert _model_summary(empty) == {"registered": 4, "reprojection_error_px": None}
    mapped = SimpleNamespace(num_points3D=lambda: 50, num_reg_images=lambda: 4,
                             compute_mean_reprojection_error=lambda: 0.123456)
    assert _model_summary(mapped) == {"registered": 4, "reprojection_error_px": 0.1235}
    untracked = SimpleNamespace(points2D=[SimpleNamespace(has_point3D=lambda: False)] * 3)
    assert _image_stats(None, untracked) == (0, None)
