"""The 3DGS optimiser: it learns a textured scene, densifies and prunes with Adam state intact."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from splatkit import Camera, Gaussians, raster
from splatkit.densify import DensifyStats, densify_and_prune
from splatkit.gaussians import logit, rgb_to_sh
from splatkit.raster import rasterize
from splatkit.train import Optimiser, TrainConfig, TrainView, evaluate, fit


def textured_wall(n_side=24, seed=0) -> Gaussians:
    """Ground truth: a wall of small opaque Gaussians with a checker + noise texture at z = 0."""
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.linspace(-1, 1, n_side), np.linspace(-0.7, 0.7, n_side))
    pts = np.c_[xs.ravel(), ys.ravel(), np.zeros(xs.size)]
    checker = ((np.floor(xs * 3) + np.floor(ys * 3)) % 2).ravel()
    colors = np.clip(0.2 + 0.6 * checker[:, None] * [1, 0.6, 0.2] + 0.15 * rng.random((xs.size, 3)), 0, 1)
    g = Gaussians.from_points(pts, colors, sh_degree=1, opacity=0.95)
    g.log_scales[:] = float(np.log(1.2 / n_side))
    return g


def wall_views(gt: Gaussians, n=12, size=(64, 48)):
    views = []
    for k, angle in enumerate(np.linspace(-0.5, 0.5, n)):
        eye = [2.5 * np.sin(angle), 0.3 * np.cos(3 * angle), -2.5 * np.cos(angle)]
        cam = Camera.look_at(eye, [0, 0, 0], up=[0, -1, 0], width=size[0], height=size[1], fov_x_deg=55,
                             name=f"v{k:02d}")
        with torch.no_grad():
            image = rasterize(gt, cam, backend="torch").rgb
        views.append(TrainView(cam, image))
    return views


def fit_wall(backend, iterations=300, size=(64, 48)):
    gt = textured_wall()
    views = wall_views(gt, size=size)
    train, held_out = [v for i, v in enumerate(views) if i % 4], views[::4]
    rng = np.random.default_rng(1)
    init = Gaussians.from_points(gt.means.numpy()[::2] + rng.normal(0, 0.02, (len(gt) // 2, 3)), sh_degree=1)
    before = evaluate(init, held_out, backend=backend)["psnr"]
    cfg = TrainConfig(iterations=iterations, densify_from=100, densify_every=50, opacity_reset_every=10_000,
                      sh_degree_every=100, max_sh_degree=1, backend=backend)
    result = fit(init, train, cfg, progress=False)
    return before, evaluate(result.gaussians, held_out, backend=backend)["psnr"], result, init


def test_fit_raises_held_out_psnr():
    before, after, result, init = fit_wall("numba")
    assert after - before >= 6.0, (before, after)
    assert len(result.gaussians) != len(init)  # densification did something


def test_backends_train_to_the_same_psnr():
    _, psnr_torch, _, _ = fit_wall("torch", iterations=150, size=(48, 36))
    _, psnr_numba, _, _ = fit_wall("numba", iterations=150, size=(48, 36))
    assert abs(psnr_torch - psnr_numba) < 0.2, (psnr_torch, psnr_numba)


def _one_step_optimiser(g, cfg):
    opt = Optimiser(g, cfg, extent=1.0)
    loss = sum((t.float() ** 2).sum() for t in opt.gaussians.tensors().values())
    loss.backward()
    opt.adam.step()
    return opt


def test_densify_clones_small_and_splits_large_keeping_adam_state():
    g = Gaussians.from_points(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float), sh_degree=0, opacity=0.5)
    g.log_scales[:] = torch.log(torch.tensor([[0.001] * 3, [0.5] * 3, [0.001] * 3]))
    cfg = TrainConfig(densify_grad_threshold=1e-3, percent_dense=0.01)
    opt = _one_step_optimiser(g, cfg)
    moment_of_third = opt.adam.state[opt.gaussians.means]["exp_avg"][2].clone()
    scale_of_large = opt.gaussians.scales[1].detach().clone()
    stats = DensifyStats(3)
    stats.grad_sum[:] = torch.tensor([1.0, 1.0, 0.0])  # hot, hot, cold
    stats.count[:] = 1
    densify_and_prune(opt, stats, cfg, extent=1.0, step=1, generator=torch.Generator().manual_seed(0))
    out = opt.gaussians
    # 0 cloned (kept + copy), 1 split into 2 (original removed), 2 kept: 1 + 1 + 1 + 2 = 5.
    assert len(out) == 5
    torch.testing.assert_close(out.scales[-1].detach(), scale_of_large / 1.6)
    state = opt.adam.state[out.means]
    assert state["exp_avg"].shape == (5, 3)
    torch.testing.assert_close(state["exp_avg"][1], moment_of_third)  # Gaussian 2 moved to slot 1
    assert float(state["exp_avg"][2:].abs().sum()) == 0.0  # fresh moments for the new ones


@pytest.mark.parametrize("budget, cloned", [(6, [0, 1, 2]), (5, [0, 1]), (4, [1]), (3, []), (100, [0, 1, 2])])
def test_budget_densifies_the_highest_gradients_that_fit(budget, cloned):
    """Over the budget, the hottest Gaussians that fit are densified (not none of them)."""
    points = np.stack([np.arange(3.0), np.zeros(3), np.zeros(3)], 1)
    g = Gaussians.from_points(points, sh_degree=0, opacity=0.5)
    g.log_scales[:] = np.log(0.001)  # all small: each densified Gaussian is cloned (+1)
    cfg = TrainConfig(densify_grad_threshold=1e-3, percent_dense=0.01, max_gaussians=budget)
    opt = _one_step_optimiser(g, cfg)
    stats = DensifyStats(3)
    stats.grad_sum[:] = torch.tensor([2.0, 3.0, 1.0])  # all hot; Gaussian 1 hottest, then 0
    stats.count[:] = 1
    densify_and_prune(opt, stats, cfg, extent=1.0, step=1, generator=torch.Generator().manual_seed(0))
    out = opt.gaussians.means.detach()
    assert len(out) == 3 + len(cloned)
    assert [round(x) for x in out[3:, 0].tolist()] == cloned  # clones are appended in index order


def test_oversized_pruning_can_be_switched_off():
    """After the first opacity reset, screen/world-oversized Gaussians are pruned unless told not to."""
    points = np.stack([np.arange(3.0), np.zeros(3), np.zeros(3)], 1)
    g = Gaussians.from_points(points, sh_degree=0, opacity=0.5)
    g.log_scales[:] = np.log(0.001)
    g.log_scales[1] = np.log(5.0)  # Gaussian 1: larger than 0.1 x extent
    cfg = TrainConfig(densify_grad_threshold=1.0)
    late = cfg.opacity_reset_every + 100
    for prune_oversized, count in ((True, 2), (False, 3)):
        opt = _one_step_optimiser(g, cfg)
        densify_and_prune(opt, DensifyStats(3), cfg, extent=1.0, step=late, generator=torch.Generator(),
                          prune_oversized=prune_oversized)
        assert len(opt.gaussians) == count


def test_prune_needs_both_opacities_low():
    g = Gaussians.from_points(np.eye(3), sh_degree=0, opacity=0.001).with_change(0, opacity=0.5)
    g.change_opacity_logits[0] = logit(0.001)  # Gaussian 0: both low -> pruned
    opt = _one_step_optimiser(g, TrainConfig())
    densify_and_prune(opt, DensifyStats(3), TrainConfig(), extent=10.0, step=1, generator=torch.Generator())
    assert len(opt.gaussians) == 2


def test_change_only_training_leaves_colours_untouched():
    gt = textured_wall(n_side=12)
    views = wall_views(gt, n=4, size=(32, 24))
    g = gt.with_change(0, value=0.0, opacity=0.1)
    target = torch.zeros(24, 32)
    target[6:18, 8:24] = 1.0
    cfg = TrainConfig(iterations=60, train_colors=False, backend="torch")
    change_views = [TrainView(v.camera, None, target) for v in views]
    out = fit(g, change_views, cfg, progress=False).gaussians
    assert torch.equal(out.sh_dc, g.sh_dc) and torch.equal(out.means, g.means)
    assert not torch.equal(out.change, g.change)


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_change_only_training_projects_each_view_once_with_the_same_result(backend, monkeypatch):
    gt = textured_wall(n_side=12)
    views = wall_views(gt, n=3, size=(32, 24))
    g = gt.with_change(0, value=0.0, opacity=0.1)
    target = torch.zeros(24, 32)
    target[6:18, 8:24] = 1.0
    change_views = [TrainView(v.camera, None, target) for v in views]
    cfg = TrainConfig(iterations=12, train_colors=False, backend=backend)
    calls = []
    project_view = raster.project_view
    monkeypatch.setattr(raster, "project_view", lambda *a, **k: calls.append(a[1].name) or project_view(*a, **k))
    cached = fit(g, change_views, cfg, progress=False).gaussians
    assert sorted(calls) == sorted(v.camera.name for v in views)
    monkeypatch.setattr(raster.ViewGeometries, "get", lambda *a: None)  # project and bin at every step
    fresh = fit(g, change_views, cfg, progress=False).gaussians
    for name, tensor in cached.tensors().items():
        assert torch.equal(tensor, fresh.tensors()[name]), name


def test_fit_rejects_bad_input():
    with pytest.raises(ValueError, match="no training views"):
        fit(textured_wall(4), [], TrainConfig(iterations=1), progress=False)
    with pytest.raises(ValueError, match="no Gaussians"):
        cam = Camera.look_at([0, 0, -2], [0, 0, 0], up=[0, -1, 0], width=8, height=8)
        fit(Gaussians.empty(), [TrainView(cam, torch.zeros(3, 8, 8))], TrainConfig(iterations=1), progress=False)


def test_sh_rgb_helper():
    assert float(rgb_to_sh(0.5)) == 0.0


def test_start_step_continues_the_schedule():
    """A run with ``start_step`` takes the later steps: its lr, densification and resets follow them."""
    gt = textured_wall(n_side=12)
    views = wall_views(gt, n=4, size=(32, 24))
    init = Gaussians.from_points(gt.means.numpy(), sh_degree=0)
    seen: list[tuple[int, int]] = []
    cfg = TrainConfig(iterations=60, densify_from=500, densify_every=50, densify_grad_threshold=0.0,
                      opacity_reset_every=3000, max_sh_degree=0)

    def record(step, g, loss):
        seen.append((step, len(g)))

    fresh = fit(init, views, cfg, progress=False, callback=record)
    assert [s for s, _ in seen] == list(range(1, 61))
    assert fresh.n_gaussians[-1] == len(init)  # steps 1..60 are before densify_from
    seen.clear()
    later = fit(init, views, replace(cfg, start_step=1000), progress=False, callback=record)
    assert [s for s, _ in seen] == list(range(1001, 1061))
    grown_at = next(s for s, n in seen if n != len(init))
    assert grown_at == 1050  # the first densification step of the continued schedule
    assert later.n_gaussians[-1] > len(init)



def test_a_model_starting_at_its_budget_keeps_its_oversized_gaussians():
    """Continuing a capped model: the first densification round must not prune what it cannot regrow."""
    gt = textured_wall(n_side=12)
    views = wall_views(gt, n=4, size=(32, 24))
    big = Gaussians.from_points(np.zeros((1, 3)), sh_degree=1, opacity=0.5)
    big.log_scales[:] = float(np.log(2.0))  # far above 0.1 x the scene extent
    init = Gaussians.concat([gt, big])
    cfg = TrainConfig(iterations=10, start_step=3000, densify_every=10, max_sh_degree=1)

    def largest(result):
        return float(result.gaussians.scales.max())

    assert largest(fit(init, views, replace(cfg, max_gaussians=len(init)), progress=False)) > 1.0
    assert largest(fit(init, views, cfg, progress=False)) < 1.0  # unbounded: pruned as in 3DGS


def test_training_without_the_depth_channel_gives_the_same_model(monkeypatch):
    """fit renders with ``depth=False`` (its loss reads no depth): the trained model, densification
    included, is bit for bit the one a fit that composites depth too would give."""
    import splatkit.train as train

    gt = textured_wall(n_side=12)
    views = wall_views(gt, n=4, size=(40, 30))
    init = Gaussians.from_points(gt.means.numpy()[::2], sh_degree=1)
    cfg = TrainConfig(iterations=40, densify_from=10, densify_every=10, opacity_reset_every=10_000,
                      sh_degree_every=20, max_sh_degree=1, backend="numba")
    calls = []

    def counting(*args, **kwargs):
        calls.append(kwargs["depth"])
        return rasterize(*args, **kwargs)

    monkeypatch.setattr(train, "rasterize", counting)
    lean = fit(init, views, cfg, progress=False)
    monkeypatch.setattr(train, "rasterize", lambda *a, **k: rasterize(*a, **{**k, "depth": True}))
    full = fit(init, views, cfg, progress=False)
    assert calls and not any(calls)
    assert len(lean.gaussians) > len(init)  # densification ran
    assert lean.losses == full.losses
    for name, tensor in lean.gaussians.tensors().items():
        assert torch.equal(tensor, full.gaussians.tensors()[name]), name
