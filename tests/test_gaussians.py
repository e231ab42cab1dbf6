"""Gaussian sets: initialisation from points and the standard 3DGS PLY layout."""

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement

from splatkit import Gaussians
from splatkit.gaussians import SH_C0


def random_gaussians(n=50, sh_degree=3, change_degree=None, seed=0):
    g = Gaussians.from_points(np.random.default_rng(seed).normal(size=(n, 3)), sh_degree=sh_degree)
    torch.manual_seed(seed)
    for t in g.tensors().values():
        t.normal_()
    if change_degree is not None:
        g = g.with_change(change_degree)
        g.change.normal_()
        g.change_opacity_logits.normal_()
    return g


def test_from_points_scales_are_knn_distances():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3], [10, 10, 10]], dtype=float)
    g = Gaussians.from_points(pts, np.full((5, 3), 255, np.uint8), sh_degree=1)
    # The origin's 3 nearest neighbours are at distances 1, 2, 3.
    assert float(g.scales[0, 0]) == pytest.approx(np.sqrt((1 + 4 + 9) / 3), rel=1e-6)
    np.testing.assert_allclose((SH_C0 * g.sh_dc + 0.5).numpy(), 1.0, atol=1e-6)
    assert g.sh_rest.shape == (5, 3, 3)
    np.testing.assert_allclose(g.opacities.numpy(), 0.1, atol=1e-6)


@pytest.mark.parametrize("sh_degree,change_degree", [(3, None), (0, 0), (3, 2)])
def test_ply_round_trip_is_bit_exact(tmp_path, sh_degree, change_degree):
    g = random_gaussians(sh_degree=sh_degree, change_degree=change_degree)
    path = g.save_ply(tmp_path / "model.ply")
    back = Gaussians.load_ply(path)
    assert back.tensors().keys() == g.tensors().keys()
    for name, value in g.tensors().items():
        assert torch.equal(back.tensors()[name], value), name


def test_ply_has_standard_attribute_order(tmp_path):
    path = random_gaussians(n=3, change_degree=0).save_ply(tmp_path / "m.ply")
    names = PlyData.read(str(path))["vertex"].data.dtype.names
    expected = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", *(f"f_rest_{i}" for i in range(45)),
                "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3", "change_0",
                "change_opacity"]
    assert list(names) == expected


def test_f_rest_is_channel_major(tmp_path):
    g = random_gaussians(n=2, sh_degree=1)
    path = g.save_ply(tmp_path / "m.ply")
    v = PlyData.read(str(path))["vertex"].data
    # 3DGS stores all red coefficients first: f_rest_0..2 are (k=1..3, red).
    np.testing.assert_array_equal([v["f_rest_1"][0], v["f_rest_3"][0]],
                                  [g.sh_rest[0, 1, 0].item(), g.sh_rest[0, 0, 1].item()])


def test_ply_missing_attribute_fails_clearly(tmp_path):
    data = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("opacity", "f4")])
    path = tmp_path / "points.ply"
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))
    with pytest.raises(ValueError, match=r"missing vertex attributes .*f_dc_0"):
        Gaussians.load_ply(path)


def test_corrupt_or_missing_ply(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"not a ply at all")
    with pytest.raises(ValueError, match="not a readable PLY"):
        Gaussians.load_ply(bad)
    with pytest.raises(FileNotFoundError):
        Gaussians.load_ply(tmp_path / "nope.ply")


def test_shape_validation():
    g = random_gaussians(n=4)
    with pytest.raises(ValueError, match="sh_rest"):
        Gaussians(g.means, g.log_scales, g.quats, g.opacity_logits, g.sh_dc, torch.zeros(4, 5, 3))


def test_concat_keeps_order_and_rejects_mixed_fields():
    a = Gaussians.from_points(np.zeros((2, 3)), sh_degree=1)
    b = Gaussians.from_points(np.ones((3, 3)), sh_degree=1)
    both = Gaussians.concat([a, b])
    assert len(both) == 5
    np.testing.assert_array_equal(both.means.numpy(), np.r_[np.zeros((2, 3)), np.ones((3, 3))])
    with pytest.raises(ValueError, match="differ in their fields"):
        Gaussians.concat([a, b.with_change(0)])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_check_finite_names_the_parameter_with_a_non_finite_value(dtype, bad):
    g = random_gaussians(n=20, change_degree=0)
    g = Gaussians(**{k: v.to(dtype) for k, v in g.tensors().items()})
    g.check_finite()
    for name in ("means", "sh_rest", "change_opacity_logits"):
        broken = Gaussians(**{k: v.clone().requires_grad_(True) for k, v in g.tensors().items()})
        with torch.no_grad():
            getattr(broken, name).view(-1)[7] = bad
        with pytest.raises(ValueError, match=f"Gaussians.{name} has non-finite values in 1 of 20"):
            broken.check_finite()
