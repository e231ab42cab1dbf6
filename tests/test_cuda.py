"""The CUDA backends against the CPU torch reference (run where torch sees a GPU; skipped elsewhere).

* torch on CUDA and gsplat: forward within 1e-4, gradients within 1e-3 relative (float32), the
  change stream included. The scene keeps opacities below 0.35, where gsplat's kernels and
  splatkit's contract coincide (gsplat_backend's docstring: no 3-sigma cut-off, α clamp 0.999);
* a short fit on CUDA reaches the CPU run's held-out PSNR within 0.5 dB.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch

from splatkit import Camera, Gaussians
from splatkit.gaussians import logit
from splatkit.raster import change_stream, rasterize
from splatkit.train import TrainConfig, TrainView, evaluate, fit

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")]
needs_gsplat = pytest.mark.skipif(importlib.util.find_spec("gsplat") is None, reason="gsplat not installed")
BACKENDS = ["torch", pytest.param("gsplat", marks=needs_gsplat)]


def camera(width=64, height=48):
    return Camera.look_at([0.4, -0.3, -3.0], [0, 0, 0], up=[0, -1, 0], width=width, height=height, fov_x_deg=50,
                          name="cam")


def scene(n=300, seed=0) -> Gaussians:
    """Random anisotropic Gaussians, SH degree 2, change channels; opacities in [0.05, 0.34]."""
    rng = np.random.default_rng(seed)
    g = Gaussians.from_points(rng.uniform(-0.9, 0.9, (n, 3)), rng.random((n, 3)), sh_degree=2).with_change(0)
    f32 = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    values = {
        **g.tensors(),
        "log_scales": f32(np.log(rng.uniform(0.03, 0.12, (n, 3)))),
        "quats": f32(rng.normal(size=(n, 4))),
        "opacity_logits": f32([logit(o) for o in rng.uniform(0.05, 0.34, n)]),
        "sh_rest": f32(0.2 * rng.normal(size=(n, 8, 3))),
        "change": f32(rng.normal(0.0, 1.0, (n, 1))),
        "change_opacity_logits": f32([logit(o) for o in rng.uniform(0.05, 0.34, n)]),
    }
    return Gaussians(**values)


def render_and_grads(g: Gaussians, backend: str, device: str, rgb: bool = True):
    g = Gaussians(**{k: v.detach().to(device).requires_grad_(True) for k, v in g.tensors().items()})
    cam = camera()
    out = rasterize(g, cam, background=(0.1, 0.2, 0.3), extra={"change": change_stream(g, cam)}, backend=backend,
                    rgb=rgb)
    w = torch.linspace(0.5, 1.5, cam.width * cam.height, device=device).reshape(cam.height, cam.width)
    loss = (out.extra["change"][0] * w).sum() + out.extra_alpha["change"].sum()
    images = {"change": out.extra["change"], "change_alpha": out.extra_alpha["change"]}
    if rgb:
        assert out.rgb is not None and out.depth is not None and out.alpha is not None
        loss = loss + (out.rgb * w).sum() + 0.1 * (out.depth * w).sum() + out.alpha.sum()
        images.update(rgb=out.rgb, alpha=out.alpha, depth=out.depth)
    loss.backward()
    assert out.means2d is not None and out.means2d.grad is not None and out.radii is not None
    grads = {k: v.grad for k, v in g.tensors().items() if v.grad is not None}
    grads["means2d"] = out.means2d.grad
    cpu = lambda d: {k: v.detach().cpu() for k, v in d.items()}  # noqa: E731
    return cpu(images), cpu(grads), out.radii.cpu()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("rgb", [True, False])
def test_cuda_backend_matches_the_cpu_reference(backend, rgb):
    g = scene()
    ref_images, ref_grads, ref_radii = render_and_grads(g, "torch", "cpu", rgb)
    images, grads, radii = render_and_grads(g, backend, "cuda", rgb)
    for name, ref in ref_images.items():
        # Depth is Σ z w / alpha in scene units: its tolerance scales with the depths.
        tol = 1e-4 * (max(1.0, float(ref.abs().max())) if name == "depth" else 1.0)
        assert float((images[name] - ref).abs().max()) <= tol, name
    visible = ref_radii > 0
    drawn = radii > 0
    # gsplat >= 1.5 culls by an opacity-aware extent: a Gaussian it skips paints nothing in the reference either.
    assert torch.equal(drawn, visible) if backend == "torch" else bool((drawn <= visible).all())
    assert int((radii - ref_radii)[drawn].abs().max()) <= 1  # a ceil may flip on float rounding
    ref_grads["means2d"] = ref_grads["means2d"][visible]
    grads["means2d"] = grads["means2d"][visible]
    assert grads.keys() == ref_grads.keys()
    for name, ref in ref_grads.items():
        relative = float((grads[name] - ref).norm() / ref.norm().clamp_min(1e-12))
        assert relative <= 1e-3, (name, relative)


def wall_views(n=12, size=(64, 48)):
    """A textured wall of small opaque Gaussians seen from an arc of cameras (as tests/test_train.py)."""
    rng = np.random.default_rng(0)
    xs, ys = np.meshgrid(np.linspace(-1, 1, 24), np.linspace(-0.7, 0.7, 24))
    checker = ((np.floor(xs * 3) + np.floor(ys * 3)) % 2).ravel()
    colors = np.clip(0.2 + 0.6 * checker[:, None] * [1, 0.6, 0.2] + 0.15 * rng.random((xs.size, 3)), 0, 1)
    gt = Gaussians.from_points(np.c_[xs.ravel(), ys.ravel(), np.zeros(xs.size)], colors, sh_degree=1, opacity=0.95)
    gt.log_scales[:] = float(np.log(1.2 / 24))
    views = []
    for k, angle in enumerate(np.linspace(-0.5, 0.5, n)):
        eye = [2.5 * np.sin(angle), 0.3 * np.cos(3 * angle), -2.5 * np.cos(angle)]
        cam = Camera.look_at(eye, [0, 0, 0], up=[0, -1, 0], width=size[0], height=size[1], fov_x_deg=55,
                             name=f"v{k:02d}")
        with torch.no_grad():
            views.append(TrainView(cam, rasterize(gt, cam, backend="torch").rgb))
    return gt, views


@pytest.mark.parametrize("backend", BACKENDS)
def test_short_fit_on_cuda_reaches_the_cpu_psnr(backend):
    gt, views = wall_views()
    train, held_out = [v for i, v in enumerate(views) if i % 4], views[::4]
    rng = np.random.default_rng(1)
    init = Gaussians.from_points(gt.means.numpy()[::2] + rng.normal(0, 0.02, (len(gt) // 2, 3)), sh_degree=1)
    cfg = TrainConfig(iterations=300, densify_from=100, densify_every=50, opacity_reset_every=10_000,
                      sh_degree_every=100, max_sh_degree=1)
    cpu = fit(init, train, TrainConfig(**{**vars(cfg), "backend": "torch", "device": "cpu"}), progress=False)
    seen = []
    gpu = fit(init, train, TrainConfig(**{**vars(cfg), "backend": backend, "device": "cuda"}), progress=False,
              callback=lambda step, g, loss: seen.append(g.device.type))
    assert set(seen) == {"cuda"}  # trained on the GPU ...
    assert gpu.gaussians.device.type == "cpu"  # ... and returned where the initial model was
    psnr_cpu = evaluate(cpu.gaussians, held_out, backend="torch")["psnr"]
    psnr_gpu = evaluate(gpu.gaussians, held_out, backend="torch")["psnr"]
    assert psnr_cpu > evaluate(init, held_out, backend="torch")["psnr"] + 6.0  # the fit did learn
    assert abs(psnr_gpu - psnr_cpu) <= 0.5, (psnr_cpu, psnr_gpu)
