"""The gsplat adapter's argument mapping, checked on the CPU against a fake ``gsplat`` module.

The fake implements ``gsplat.rasterization`` with splatkit's torch reference (projection, SH, binning,
compositing), returning gsplat's shapes: a camera axis first, ``meta["means2d"]`` an intermediate
tensor of the graph. So the packing / unpacking, the second call of the change stream and the units
of the densification gradient are checked without CUDA; tests/test_cuda.py checks the real gsplat.
"""

from __future__ import annotations

import importlib.machinery
import sys
import types

import numpy as np
import pytest
import torch

import splatkit.raster as raster
from splatkit import Camera, Gaussians
from splatkit.densify import DensifyStats
from splatkit.errors import ConfigError
from splatkit.gaussians import logit
from splatkit.raster import change_stream, rasterize, resolve_backend
from splatkit.raster.gsplat_backend import load_gsplat, screen_radii
from splatkit.raster.projection import DILATION, NEAR_PLANE, Projected, bin_gaussians, project_gaussians
from splatkit.raster.sh import eval_sh
from splatkit.raster.torch_backend import composite
from splatkit.train import TrainConfig, TrainView, fit


def _fake_rasterization(calls: list[dict], per_axis_radii: bool):
    def rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height, near_plane=0.01,
                      far_plane=1e10, radius_clip=0.0, eps2d=0.3, sh_degree=None, packed=True, tile_size=16,
                      backgrounds=None, render_mode="RGB", sparse_grad=False, absgrad=False,
                      rasterize_mode="classic", **unused):
        calls.append(dict(opacities=opacities.detach().clone(), colors=colors.detach().clone(),
                          viewmats=viewmats.detach().clone(), Ks=Ks.detach().clone(), width=width, height=height,
                          near_plane=near_plane, radius_clip=radius_clip, eps2d=eps2d, sh_degree=sh_degree,
                          packed=packed, backgrounds=backgrounds, render_mode=render_mode,
                          rasterize_mode=rasterize_mode, unused=unused))
        p = project_gaussians(means, quats, scales, viewmats[0], Ks[0], width, height)
        means2d = p.means2d[None]  # what gsplat hands out: the camera axis first, upstream of the compositing
        if sh_degree is not None:
            campos = torch.linalg.inv(viewmats[0])[:3, 3]
            colors = eval_sh(sh_degree, colors, torch.nn.functional.normalize(means - campos, dim=-1))
        bg = torch.zeros(colors.shape[1]) if backgrounds is None else backgrounds[0]
        if render_mode == "RGB+D":
            colors = torch.cat([colors, p.depths[:, None]], dim=1)
            bg = torch.cat([bg, bg.new_zeros(1)])
        bins = bin_gaussians(Projected(means2d[0], p.conics, p.depths, p.radii), width, height)
        image, alpha, _, _ = composite(means2d[0], p.conics, opacities, colors, bins, width, height, bg)
        radii = torch.stack([p.radii, p.radii], dim=-1) if per_axis_radii else p.radii
        meta = {"means2d": means2d, "radii": radii[None], "conics": p.conics[None], "depths": p.depths[None]}
        return image[None], alpha[None, ..., None], meta

    return rasterization


@pytest.fixture(params=["gsplat-1.4", "gsplat-1.5"])
def fake_gsplat(request, monkeypatch):
    """A fake gsplat in sys.modules (radii scalar as in 1.4, or per axis as in 1.5); its calls are recorded."""
    calls: list[dict] = []
    module = types.ModuleType("gsplat")
    module.__spec__ = importlib.machinery.ModuleSpec("gsplat", None)
    module.rasterization = _fake_rasterization(calls, per_axis_radii=request.param == "gsplat-1.5")
    monkeypatch.setitem(sys.modules, "gsplat", module)
    monkeypatch.setattr(raster, "CUDA_ONLY", ())  # let the adapter run on CPU tensors
    return calls


def camera(width=40, height=30):
    return Camera.look_at([0.3, -0.2, -3.0], [0, 0, 0], up=[0, -1, 0], width=width, height=height, fov_x_deg=50,
                          name="cam")


def scene(n=60, seed=0) -> Gaussians:
    """Random Gaussians with colour SH degree 1 and change channels, every parameter a leaf needing grad."""
    rng = np.random.default_rng(seed)
    g = Gaussians.from_points(rng.uniform(-0.8, 0.8, (n, 3)), rng.random((n, 3)), sh_degree=1, opacity=0.5)
    g = g.with_change(0, value=0.5, opacity=0.3)
    f32 = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    tensors = dict(
        log_scales=f32(np.log(rng.uniform(0.04, 0.15, (n, 3)))),
        quats=f32(rng.normal(size=(n, 4))),
        opacity_logits=f32([logit(o) for o in rng.uniform(0.1, 0.9, n)]),
        sh_rest=f32(0.2 * rng.normal(size=(n, 3, 3))),
        change=f32(rng.normal(0.0, 1.0, (n, 1))),
        change_opacity_logits=f32([logit(o) for o in rng.uniform(0.1, 0.9, n)]),
    )
    values = {**g.tensors(), **tensors}
    return Gaussians(**{k: v.detach().clone().requires_grad_(True) for k, v in values.items()})


def render_and_backward(g: Gaussians, backend: str, rgb: bool = True):
    """Forward images and every gradient of a loss on all outputs (colour, depth, change)."""
    cam = camera()
    out = rasterize(g, cam, background=(0.1, 0.2, 0.3), extra={"change": change_stream(g, cam)}, backend=backend,
                    rgb=rgb)
    w = torch.linspace(0.5, 1.5, cam.width * cam.height).reshape(cam.height, cam.width)
    loss = (out.extra["change"][0] * w).sum() + (out.extra_alpha["change"] * w.T.reshape(w.shape)).sum()
    images = {"extra": out.extra["change"], "extra_alpha": out.extra_alpha["change"]}
    if rgb:
        assert out.rgb is not None and out.depth is not None and out.alpha is not None
        loss = loss + (out.rgb * w).sum() + 0.1 * (out.depth * w).sum() + out.alpha.sum()
        images.update(rgb=out.rgb, alpha=out.alpha, depth=out.depth)
    loss.backward()
    grads = {k: v.grad.clone() for k, v in g.tensors().items() if v.grad is not None}
    return out, images, grads


@pytest.mark.parametrize("rgb", [True, False])
def test_adapter_matches_the_reference_forward_and_backward(fake_gsplat, rgb):
    ref_out, ref_images, ref_grads = render_and_backward(scene(), "torch", rgb)
    out, images, grads = render_and_backward(scene(), "gsplat", rgb)
    assert len(fake_gsplat) == (2 if rgb else 1)
    assert images.keys() == ref_images.keys()
    for name, image in images.items():
        assert image.shape == ref_images[name].shape, name
        torch.testing.assert_close(image, ref_images[name], atol=1e-5, rtol=1e-5, msg=name)
    assert grads.keys() == ref_grads.keys()
    for name, grad in grads.items():
        torch.testing.assert_close(grad, ref_grads[name], atol=1e-5, rtol=1e-4, msg=name)
    if not rgb:
        assert out.rgb is None and out.alpha is None and out.depth is None
    assert out.radii.dtype == torch.int32
    assert torch.equal(out.radii, ref_out.radii)
    # Densification statistics in the same units: the summed gradient of both calls is the shared projection's.
    assert out.means2d.grad is not None and out.means2d.grad.shape == (len(out.radii), 2)
    visible = ref_out.radii > 0
    torch.testing.assert_close(out.means2d.grad[visible], ref_out.means2d.grad[visible], atol=1e-6, rtol=1e-4)
    torch.testing.assert_close(out.means2d[visible], ref_out.means2d.detach()[visible])
    stats, ref_stats = DensifyStats(len(visible)), DensifyStats(len(visible))
    stats.add(out.means2d.grad, out.radii, 40, 30)
    ref_stats.add(ref_out.means2d.grad, ref_out.radii, 40, 30)
    torch.testing.assert_close(stats.grad_sum, ref_stats.grad_sum)


def test_change_stream_gradient_reaches_means2d(fake_gsplat):
    """A loss on the change stream alone still moves the screen positions (the second call's tap)."""
    g = scene()
    cam = camera()
    out = rasterize(g, cam, extra={"change": change_stream(g, cam)}, backend="gsplat")
    out.extra["change"].sum().backward()
    assert out.means2d.grad is not None and float(out.means2d.grad.abs().sum()) > 0
    assert float(g.change_opacity_logits.grad.abs().sum()) > 0
    assert g.sh_dc.grad is None  # the colour call is not on the loss's path


def test_argument_mapping(fake_gsplat):
    g = scene()
    cam = camera()
    stream = change_stream(g, cam)
    rasterize(g, cam, background=(0.1, 0.2, 0.3), sh_degree=1, extra={"change": stream}, backend="gsplat")
    colour, change = fake_gsplat
    for call in (colour, change):
        assert call["packed"] is False and call["rasterize_mode"] == "classic"
        assert call["eps2d"] == DILATION and call["near_plane"] == NEAR_PLANE and call["radius_clip"] == 0.0
        assert (call["width"], call["height"]) == (cam.width, cam.height)
        np.testing.assert_allclose(call["viewmats"].numpy(), cam.world_to_camera[None], atol=1e-6)
        np.testing.assert_allclose(call["Ks"].numpy(), cam.K[None], atol=1e-6)
        assert call["unused"] == {}
    assert colour["render_mode"] == "RGB+D" and colour["sh_degree"] == 1
    assert colour["colors"].shape == (len(g), 4, 3)
    torch.testing.assert_close(colour["opacities"], g.opacities.detach())
    torch.testing.assert_close(colour["backgrounds"], torch.tensor([[0.1, 0.2, 0.3]]))
    assert change["render_mode"] == "RGB" and change["sh_degree"] is None and change["backgrounds"] is None
    torch.testing.assert_close(change["opacities"], torch.sigmoid(g.change_opacity_logits.detach()))
    torch.testing.assert_close(change["colors"], stream.values.detach())


def test_without_depth_the_colour_call_renders_rgb_alone(fake_gsplat):
    g = scene()
    cam = camera()
    full = rasterize(g, cam, backend="gsplat")
    lean = rasterize(g, cam, backend="gsplat", depth=False)
    colour = fake_gsplat[-1]
    assert colour["render_mode"] == "RGB"
    assert lean.depth is None and full.depth is not None
    torch.testing.assert_close(lean.rgb, full.rgb)
    torch.testing.assert_close(lean.alpha, full.alpha)


def test_sh_degree_below_the_stored_one_slices_the_coefficients(fake_gsplat):
    g = scene()
    rasterize(g, camera(), sh_degree=0, backend="gsplat")
    assert fake_gsplat[0]["sh_degree"] == 0 and fake_gsplat[0]["colors"].shape == (len(g), 1, 3)


def test_screen_radii_follow_splatkit_not_gsplat():
    """Radii from the conics (splatkit's 3-sigma bound), gsplat's radii only decide what was drawn."""
    p = project_gaussians(scene().means, scene().quats, scene().scales, torch.tensor(camera().world_to_camera,
                          dtype=torch.float32), torch.tensor(camera().K, dtype=torch.float32), 40, 30)
    drawn = p.radii > 0
    tighter = torch.where(drawn, torch.ones_like(p.radii), p.radii)  # opacity-aware radii of gsplat >= 1.5
    assert torch.equal(screen_radii(p.conics, tighter), p.radii)
    assert torch.equal(screen_radii(p.conics, torch.stack([tighter, tighter], -1)), p.radii)


def test_fit_through_the_adapter_densifies_as_the_reference(fake_gsplat):
    rng = np.random.default_rng(3)
    gt = scene(80, seed=1)
    views = []
    for k, angle in enumerate(np.linspace(-0.4, 0.4, 4)):
        cam = Camera.look_at([3 * np.sin(angle), 0.2, -3 * np.cos(angle)], [0, 0, 0], up=[0, -1, 0], width=32,
                             height=24, fov_x_deg=50, name=f"v{k}")
        with torch.no_grad():
            image = rasterize(gt, cam, backend="torch").rgb
        views.append(TrainView(cam, image))
    init = Gaussians.from_points(gt.means.detach().numpy() + rng.normal(0, 0.05, (80, 3)), sh_degree=1)
    cfg = TrainConfig(iterations=40, densify_from=5, densify_every=10, densify_grad_threshold=2e-5,
                      opacity_reset_every=10_000, max_sh_degree=1)
    ref = fit(init, views, TrainConfig(**{**vars(cfg), "backend": "torch"}), progress=False)
    out = fit(init, views, TrainConfig(**{**vars(cfg), "backend": "gsplat"}), progress=False)
    assert ref.n_gaussians[-1] != len(init)  # densification happened
    assert out.n_gaussians == ref.n_gaussians
    np.testing.assert_allclose(out.losses, ref.losses, rtol=1e-3)


def test_missing_gsplat_raises_config_error_with_the_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "gsplat", None)  # import gsplat -> ImportError
    with pytest.raises(ConfigError, match=r"pip install splatkit-cd\[gpu\]"):
        load_gsplat()
    monkeypatch.setattr(raster, "CUDA_ONLY", ())
    with pytest.raises(ConfigError, match="gsplat"):
        rasterize(scene(), camera(), backend="gsplat")


def test_gsplat_on_cpu_tensors_is_refused_before_training():
    with pytest.raises(ConfigError, match="needs CUDA tensors"):
        rasterize(scene(), camera(), backend="gsplat")
    view = TrainView(camera(), torch.zeros(3, 30, 40))
    with pytest.raises(ConfigError, match="needs CUDA tensors"):
        fit(scene().detach(), [view], TrainConfig(iterations=1, backend="gsplat"), progress=False)


def test_float64_is_refused(fake_gsplat):
    g = scene().detach()
    g64 = Gaussians(**{k: v.double() for k, v in g.tensors().items()})
    with pytest.raises(ConfigError, match="float32"):
        rasterize(g64, camera(), backend="gsplat")


def test_auto_backend_per_device(monkeypatch):
    monkeypatch.delenv("SPLATKIT_RASTER_BACKEND", raising=False)
    cuda = torch.device("cuda")  # a device object needs no GPU
    assert resolve_backend("auto", "cpu") == "numba"
    monkeypatch.setitem(sys.modules, "gsplat", None)
    assert resolve_backend("auto", cuda) == "torch"
    module = types.ModuleType("gsplat")
    module.__spec__ = importlib.machinery.ModuleSpec("gsplat", None)
    monkeypatch.setitem(sys.modules, "gsplat", module)
    assert resolve_backend("auto", cuda) == "gsplat"
    assert resolve_backend("torch", cuda) == "torch"
    with pytest.raises(ConfigError, match="CPU only"):
        resolve_backend("numba", cuda)
    with pytest.raises(ConfigError, match="unknown rasterizer backend 'cudnn'"):
        resolve_backend("cudnn", "cpu")
    monkeypatch.setenv("SPLATKIT_RASTER_BACKEND", "numba")
    with pytest.raises(ConfigError, match="SPLATKIT_RASTER_BACKEND"):
        resolve_backend("auto", cuda)
    assert resolve_backend("auto", "cpu") == "numba"
