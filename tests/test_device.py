"""Device settings on the CPU: names resolve, bad ones fail clearly, the kernels create no CPU tensors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from splatkit import Camera, Gaussians
from splatkit.densify import DensifyStats
from splatkit.errors import ConfigError
from splatkit.raster import change_stream, rasterize
from splatkit.raster.projection import project_gaussians
from splatkit.train import TrainConfig, TrainView, fit, resolve_device


def test_auto_resolves_to_cuda_only_where_torch_sees_one():
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected
    assert resolve_device("AUTO").type == expected
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")


@pytest.mark.parametrize("name", ["gpu", "tpu", "", "cuda:x", "mps", "meta"])
def test_bad_device_names_raise_config_error(name):
    with pytest.raises(ConfigError, match="device must be 'cpu', 'cuda', 'cuda:N' or 'auto'"):
        resolve_device(name)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
@pytest.mark.parametrize("name", ["cuda", "cuda:0"])
def test_cuda_without_a_gpu_says_how_to_get_one(name):
    with pytest.raises(ConfigError, match="no CUDA device.*device 'cpu'"):
        resolve_device(name)


def _views():
    cam = Camera.look_at([0, 0, -3], [0, 0, 0], up=[0, -1, 0], width=24, height=16, fov_x_deg=50, name="v")
    return [TrainView(cam, torch.full((3, 16, 24), 0.5))]


def _points():
    return Gaussians.from_points(np.random.default_rng(0).uniform(-0.5, 0.5, (30, 3)), sh_degree=0)


def test_fit_checks_the_device_before_training():
    with pytest.raises(ConfigError, match="device"):
        fit(_points(), _views(), TrainConfig(iterations=1, device="gpu"), progress=False)


def test_auto_on_the_cpu_is_the_cpu_run_exactly():
    if torch.cuda.is_available():
        pytest.skip("auto means cuda on this machine")
    cfg = TrainConfig(iterations=12, densify=False, backend="torch")
    cpu = fit(_points(), _views(), cfg, progress=False)
    auto = fit(_points(), _views(), TrainConfig(**{**vars(cfg), "device": "auto"}), progress=False)
    assert auto.losses == cpu.losses
    assert auto.gaussians.device.type == "cpu"
    for name, value in cpu.gaussians.tensors().items():
        assert torch.equal(value, auto.gaussians.tensors()[name]), name


def test_train_view_to_its_own_device_is_itself():
    view = _views()[0]
    assert view.to("cpu") is view


def test_projection_and_streams_create_no_cpu_tensors():
    """On the meta device any tensor made without ``device=`` would be a CPU tensor and fail to mix."""
    g = _points().with_change(0).to("meta")
    cam = _views()[0].camera
    viewmat = torch.tensor(cam.world_to_camera, dtype=torch.float32, device="meta")
    K = torch.tensor(cam.K, dtype=torch.float32, device="meta")
    p = project_gaussians(g.means, g.quats, g.scales, viewmat, K, cam.width, cam.height)
    assert {t.device.type for t in (p.means2d, p.conics, p.depths, p.radii)} == {"meta"}
    stream = change_stream(g, cam)
    assert stream.values.device.type == "meta" and stream.opacities.device.type == "meta"
    stats = DensifyStats(len(g), "meta")
    stats.add(p.means2d, p.radii, cam.width, cam.height)
    assert stats.grad_sum.device.type == "meta"


def test_numba_refuses_non_cpu_tensors():
    g = _points().to("meta")
    with pytest.raises(ConfigError, match="CPU only"):
        rasterize(g, _views()[0].camera, backend="numba", check_finite=False)
