"""Relighting a 3DGS model to another capture's lighting (splatkit.relight)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from splatkit.cameras import Camera
from splatkit.gaussians import Gaussians
from splatkit.raster import rasterize
from splatkit.relight import (
    FrozenViews,
    RelightConfig,
    apply_affine,
    fitted_colors,
    neighbour_pairs,
    offset_colors,
    relight,
    relight_renders,
    render_relit,
    scaled_colors,
    total_variation,
)

SIZE = 32


def _plane(colors: np.ndarray) -> Gaussians:
    """Opaque flat Gaussians on a 16x16 grid of the z = 0 plane, one colour each (N, 3)."""
    xs = np.linspace(-1, 1, 16)
    points = np.array([(x, y, 0.0) for y in xs for x in xs])
    g = Gaussians.from_points(points, colors, sh_degree=1, opacity=0.99)
    log_scales = torch.log(torch.tensor([0.09, 0.09, 0.01])).expand(len(points), 3).clone()
    return Gaussians(g.means, log_scales, g.quats, g.opacity_logits, g.sh_dc, g.sh_rest)


def _cameras() -> list[Camera]:
    eyes = [(0.4 * np.cos(a), 0.4 * np.sin(a), 2.2) for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)]
    return [Camera.look_at(e, (0, 0, 0), up=(0, 1, 0), width=SIZE, height=SIZE, fov_x_deg=50) for e in eyes]


def _render(g: Gaussians, cameras: list[Camera]) -> np.ndarray:
    return np.stack([rasterize(g, c, backend="torch").rgb.permute(1, 2, 0).numpy() for c in cameras])


@pytest.fixture(scope="module")
def scene():
    """A grey-brown plane, its cameras, and which Gaussians a 'shadow' and a 'recolour' touch."""
    n = 256
    colors = np.tile([0.6, 0.5, 0.4], (n, 1))
    xy = _plane(colors).means.numpy()[:, :2]
    shadow = xy[:, 0] < -0.2  # a band of the plane: darker under the other lighting
    recolor = (np.abs(xy[:, 0] - 0.55) < 0.2) & (np.abs(xy[:, 1]) < 0.3)  # a patch that changes hue
    return colors, shadow, recolor, _cameras()


def _photos(colors, shadow, recolor, cameras) -> np.ndarray:
    """The 'inference photos': the shadow at 0.4x, a blue recolour, all under a warmer light."""
    lit = colors.copy()
    lit[shadow] *= 0.4
    lit[recolor] = [0.2, 0.3, 0.7]
    photos = _render(_plane(lit), cameras)
    return np.clip(photos * np.array([1.1, 1.0, 0.85]), 0, 1).astype(np.float32)


def test_scaled_colors_multiplies_every_view_colour():
    g = _plane(np.tile([0.6, 0.5, 0.4], (256, 1)))
    g.sh_rest.normal_(0, 0.05)  # view-dependent colour: the gain must scale it too
    cams = _cameras()[:2]
    gain = torch.full((len(g),), np.log(0.5))
    for cam in cams:
        ref = rasterize(g, cam, backend="torch").rgb
        half = rasterize(scaled_colors(g, gain), cam, backend="torch").rgb
        assert torch.allclose(half, 0.5 * ref, atol=1e-5)


def test_offset_colors_and_affine():
    g = _plane(np.tile([0.5, 0.5, 0.5], (256, 1)))
    cam = _cameras()[0]
    ref = rasterize(g, cam, backend="torch")
    shifted = rasterize(offset_colors(g, torch.tensor([[0.1, -0.1, 0.0]]).expand(len(g), 3)), cam, backend="torch")
    inside = ref.alpha > 0.99
    assert torch.allclose((shifted.rgb - ref.rgb)[:, inside].mean(1), torch.tensor([0.1, -0.1, 0.0]), atol=1e-3)
    affine = torch.tensor([[2.0, 0, 0, 0.1], [0, 1, 0, 0], [0, 0, 0.5, -0.1]])
    out = apply_affine(ref.rgb, affine)
    assert torch.allclose(out[0], 2 * ref.rgb[0] + 0.1) and torch.allclose(out[2], 0.5 * ref.rgb[2] - 0.1)


def _region_error(renders, photos, cameras, region_colors) -> float:
    """Mean absolute error over the pixels that ``region_colors`` (a plane marking the region in red) covers."""
    marks = _render(_plane(region_colors), cameras)[..., 0] > 0.5
    return float(np.abs(renders - photos).mean(-1)[marks].mean())


def test_gain_fits_the_shadow_but_not_the_recolour(scene):
    colors, shadow, recolor, cams = scene
    photos = _photos(colors, shadow, recolor, cams)
    g = _plane(colors)
    mark = lambda m: np.where(m[:, None], [1.0, 0, 0], [0.0, 0, 0])  # noqa: E731
    before = _render(g, cams)
    after = relight_renders(g, cams, photos, "gain", backend="torch")
    shadow_before = _region_error(before, photos, cams, mark(shadow & ~recolor))
    shadow_after = _region_error(after, photos, cams, mark(shadow & ~recolor))
    recolor_after = _region_error(after, photos, cams, mark(recolor))
    assert shadow_after < 0.3 * shadow_before  # the moved shadow and the light's colour are explained ...
    assert recolor_after > 0.1  # ... a change of hue is not: it stays for the candidate masks to find


def test_sh_mode_absorbs_the_recolour(scene):
    # A free (unsmoothed) colour offset explains the hue change too: why "gain" is the robust option.
    colors, shadow, recolor, cams = scene
    photos = _photos(colors, shadow, recolor, cams)
    mark = np.where(recolor[:, None], [1.0, 0, 0], [0.0, 0, 0])
    after = relight_renders(_plane(colors), cams, photos, RelightConfig(mode="sh", smoothness=0.0), backend="torch")
    assert _region_error(after, photos, cams, mark) < 0.06


def test_none_mode_is_the_plain_render(scene):
    colors, _, _, cams = scene
    g = _plane(colors)
    relit = relight(g, cams, _render(g, cams), RelightConfig(mode="none"), backend="torch")
    assert relit.losses == [] and torch.equal(relit.affine, torch.eye(3, 4).repeat(len(cams), 1, 1))
    np.testing.assert_allclose(render_relit(relit, cams, backend="torch"), np.clip(_render(g, cams), 0, 1), atol=1e-6)


def test_geometry_and_change_channels_stay_frozen(scene):
    colors, shadow, recolor, cams = scene
    g = _plane(colors).with_change(0, value=0.5, opacity=0.1)
    relit = relight(g, cams, _photos(colors, shadow, recolor, cams), RelightConfig(iterations=20), backend="torch")
    for name in ("means", "log_scales", "quats", "opacity_logits", "change", "change_opacity_logits"):
        assert torch.equal(getattr(relit.gaussians, name), getattr(g, name)), name
    assert not torch.equal(relit.gaussians.sh_dc, g.sh_dc)


@pytest.mark.parametrize("kwargs", [{"mode": "bilateral"}, {"iterations": 0}, {"scale": 0.0},
                                    {"lr_gain": float("nan")}])
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        RelightConfig(**kwargs)


def test_neighbour_pairs_and_total_variation():
    means = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]])
    pairs = neighbour_pairs(means, k=2)
    assert pairs.shape == (8, 2) and bool((pairs[:, 0] != pairs[:, 1]).all())
    assert set(pairs[pairs[:, 0] == 0, 1].tolist()) == {1, 2}
    flat = torch.zeros(4)
    assert float(total_variation(flat, pairs)) == 0
    step = torch.tensor([0.0, 0, 0, 1])
    # Gaussian 3 is far from the others: only the pairs that join it to them differ, by 1 each.
    expect = float(((pairs[:, 0] == 3) ^ (pairs[:, 1] == 3)).float().mean())
    assert float(total_variation(step, pairs)) == pytest.approx(expect)


def test_smoothness_keeps_a_fine_texture_out_of_the_gains():
    # A removed checkerboard decal: a per-Gaussian gain can paint it away, a smooth one cannot.
    g = _plane(np.tile([0.5, 0.5, 0.5], (256, 1)))
    xy = g.means.numpy()[:, :2]
    checker = ((np.floor(xy[:, 0] * 7.5) + np.floor(xy[:, 1] * 7.5)) % 2 == 0) & (np.abs(xy).max(1) < 0.5)
    cams = _cameras()[:3]
    decal = np.tile([0.5, 0.5, 0.5], (256, 1))
    decal[checker] = 0.15
    before = _plane(decal)  # the reference had the decal; the photos do not
    photos = _render(g, cams).astype(np.float32)
    free = relight_renders(before, cams, photos, RelightConfig(iterations=200, smoothness=0.0), backend="torch")
    smooth = relight_renders(before, cams, photos, RelightConfig(iterations=200), backend="torch")
    err = lambda r: float(np.abs(r - photos).mean())  # noqa: E731
    assert err(smooth) > 2 * err(free)


def test_the_fit_computes_each_views_weights_once(scene, monkeypatch):
    import splatkit.relight as relight_module

    colors, shadow, recolor, cams = scene
    g, photos = _plane(colors), _photos(colors, shadow, recolor, cams)
    calls = []
    weights = relight_module.blend_weights
    monkeypatch.setattr(relight_module, "blend_weights", lambda *a, **k: calls.append(a[1]) or weights(*a, **k))
    relight(g, cams, photos, RelightConfig(iterations=3 * len(cams)), backend="numba")
    assert len(calls) == len(cams)


@pytest.mark.parametrize("mode", ["gain", "sh", "affine"])
@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_the_fits_sparse_render_is_the_relit_models_render(scene, mode, backend):
    """The fit renders a view as its compositing weights times the relit colours: the rasterizer's image
    of the relit model, clamp included, and its gradient is the rasterizer's too."""
    colors, shadow, recolor, cams = scene
    g = _plane(colors)
    with torch.no_grad():  # view-dependent colours, some clamped at 0 in some views
        g.sh_rest.copy_(0.6 * torch.randn(g.sh_rest.shape, generator=torch.Generator().manual_seed(0)))
    config = RelightConfig(mode=mode, max_log_gain=0.5)
    gen = torch.Generator().manual_seed(1)
    params = None if mode == "affine" else torch.randn((len(g),) if mode == "gain" else (len(g), 3), generator=gen)
    views = FrozenViews(g.detach(), cams, backend)
    for b in (0, 3):
        unclamped = views.unclamped_colors(b)
        assert bool((unclamped < 0).any()) and bool((unclamped > 0).any())
        leaf = None if params is None else params.clone().requires_grad_(True)
        sparse = views.render(b, fitted_colors(unclamped, leaf, config))
        ref_leaf = None if params is None else params.clone().requires_grad_(True)
        if mode == "gain":
            relit = scaled_colors(g.detach(), ref_leaf.clamp(-0.5, 0.5))
        else:
            relit = g.detach() if mode == "affine" else offset_colors(g.detach(), ref_leaf)
        ref = rasterize(relit, cams[b], backend=backend).rgb
        torch.testing.assert_close(sparse, ref, rtol=0, atol=2e-5)
        if params is not None:
            upstream = torch.randn(ref.shape, generator=gen)
            (sparse * upstream).sum().backward()
            (ref * upstream).sum().backward()
            torch.testing.assert_close(leaf.grad, ref_leaf.grad, rtol=1e-4, atol=1e-5)


def test_the_fit_gives_the_same_result_on_any_torch_thread_count(scene):
    """The per-image affine's gradient reduces over every pixel; at 240x135 that split over torch's
    threads would round differently on another machine's core count."""
    colors, shadow, recolor, _ = scene
    g = _plane(colors)
    cameras = [Camera.look_at(e, (0, 0, 0), up=(0, 1, 0), width=240, height=135, fov_x_deg=50)
               for e in [(0.3, 0.1, 2.2), (-0.3, 0.0, 2.1)]]
    photos = np.clip(_render(g, cameras) * np.array([1.1, 0.9, 0.8], np.float32), 0, 1)
    before = torch.get_num_threads()
    results = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            results.append(relight(g, cameras, photos, RelightConfig(iterations=6), backend="numba"))
    finally:
        torch.set_num_threads(before)
    one, two = results
    assert torch.equal(one.affine, two.affine)
    assert torch.equal(one.gaussians.sh_dc, two.gaussians.sh_dc)
    assert torch.get_num_threads() == before
