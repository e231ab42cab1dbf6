"""The torch reference rasterizer against closed forms, a brute-force renderer and finite differences."""

import numpy as np
import pytest
import torch

from splatkit import Camera, Gaussians
from splatkit.gaussians import SH_C0, logit, rgb_to_sh
from splatkit.raster import Stream, ViewGeometries, change_stream, project_view, rasterize
from splatkit.raster.projection import project_gaussians


def axis_camera(width=48, height=32, f=40.0):
    """Camera at the origin looking down +z (identity pose)."""
    return Camera(f, f, width / 2, height / 2, width, height, np.eye(3), np.zeros(3), "axis")


def gaussians_at(means, scales, opacity, rgb, quats=None, dtype=torch.float32, sh_degree=0):
    n = len(means)
    if quats is None:
        quats = np.tile([1.0, 0, 0, 0], (n, 1))
    return Gaussians(
        means=torch.tensor(means, dtype=dtype),
        log_scales=torch.log(torch.tensor(scales, dtype=dtype)),
        quats=torch.tensor(quats, dtype=dtype),
        opacity_logits=torch.tensor([logit(o) for o in opacity], dtype=dtype),
        sh_dc=torch.tensor(rgb_to_sh(np.asarray(rgb, dtype=np.float64)), dtype=dtype),
        sh_rest=torch.zeros(n, (sh_degree + 1) ** 2 - 1, 3, dtype=dtype),
    )


def test_single_isotropic_gaussian_matches_closed_form():
    cam = axis_camera()
    z, s, o = 4.0, 0.1, 0.8
    color, bg = np.array([0.9, 0.2, 0.4]), np.array([0.1, 0.3, 0.0])
    g = gaussians_at([[0.0, 0.0, z]], [[s, s, s]], [o], [color])
    out = rasterize(g, cam, background=torch.tensor(bg, dtype=torch.float32), backend="torch")

    var = (cam.fx * s / z) ** 2 + 0.3  # J Σ Jᵀ on the optical axis, plus the dilation
    jj, ii = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    d2 = ((jj - cam.cx) ** 2 + (ii - cam.cy) ** 2) / var
    alpha = np.minimum(0.99, o * np.exp(-0.5 * d2))
    alpha[(alpha < 1 / 255) | (d2 > 9.0)] = 0.0
    expected_rgb = color[:, None, None] * alpha + (1 - alpha) * bg[:, None, None]
    np.testing.assert_allclose(out.alpha.numpy(), alpha, atol=1e-5)
    np.testing.assert_allclose(out.rgb.numpy(), expected_rgb, atol=1e-5)
    np.testing.assert_allclose(out.depth.numpy()[alpha > 0], z, rtol=1e-5)
    radius = int(np.ceil(3 * np.sqrt(var)))
    assert out.radii.tolist() == [radius]


def brute_force_render(g: Gaussians, cam: Camera, bg: np.ndarray):
    """Per-pixel front-to-back loop over all Gaussians in float64: the contract, written naively."""
    proj = project_gaussians(g.means.double(), g.quats.double(), g.scales.double(),
                             torch.tensor(cam.world_to_camera), torch.tensor(cam.K), cam.width, cam.height)
    m2d, conic, depth, radii = (x.detach().numpy() for x in (proj.means2d, proj.conics, proj.depths, proj.radii))
    opac = g.opacities.detach().double().numpy()
    colors = (SH_C0 * g.sh_dc.detach().double().numpy() + 0.5).clip(0)
    order = [i for i in np.argsort(depth, kind="stable") if radii[i] > 0]
    image = np.zeros((cam.height, cam.width, 3))
    alpha_img = np.zeros((cam.height, cam.width))
    for i in range(cam.height):
        for j in range(cam.width):
            T, c = 1.0, np.zeros(3)
            for k in order:
                dx, dy = j + 0.5 - m2d[k, 0], i + 0.5 - m2d[k, 1]
                power = -0.5 * (conic[k, 0] * dx * dx + conic[k, 2] * dy * dy) - conic[k, 1] * dx * dy
                if power > 0 or power < -4.5:
                    continue
                a = min(0.99, opac[k] * np.exp(power))
                if a < 1 / 255:
                    continue
                if T * (1 - a) < 1e-4:
                    break
                c += colors[k] * a * T
                T *= 1 - a
            image[i, j] = c + T * bg
            alpha_img[i, j] = 1 - T
    return image, alpha_img


def random_scene(n, rng, dtype=torch.float32):
    means = np.c_[rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 1.0, n), rng.uniform(2.0, 6.0, n)]
    scales = rng.uniform(0.02, 0.3, (n, 3))
    scales[: n // 5, 0] = 1e-4  # needle-thin
    means[0] = [0.0, 0.0, -1.0]  # behind the camera
    means[1] = [3.5, 0.0, 3.0]  # partly off-screen
    quats = rng.normal(size=(n, 4))
    return gaussians_at(means, scales, rng.uniform(0.05, 0.99, n), rng.uniform(0, 1, (n, 3)), quats, dtype=dtype)


def test_tile_binning_equals_brute_force():
    rng = np.random.default_rng(0)
    g = random_scene(40, rng)
    cam = axis_camera(width=45, height=37)  # not a multiple of the tile size
    bg = np.array([0.2, 0.5, 0.7])
    out = rasterize(g, cam, background=torch.tensor(bg, dtype=torch.float32), backend="torch")
    image, alpha = brute_force_render(g, cam, bg)
    assert out.radii[0] == 0  # behind the camera: culled
    np.testing.assert_allclose(out.rgb.permute(1, 2, 0).numpy(), image, atol=1e-5)
    np.testing.assert_allclose(out.alpha.numpy(), alpha, atol=1e-5)


def test_saturated_pixels_stop_early():
    # 30 near-opaque Gaussians stacked on the axis: the pixel stops once T would drop below 1e-4.
    n, o = 30, 0.985
    means = [[0.0, 0.0, 2.0 + 0.1 * k] for k in range(n)]
    rgb = [[1.0, 0.0, 0.0]] * 2 + [[0.0, 1.0, 0.0]] * (n - 2)
    g = gaussians_at(means, [[0.5] * 3] * n, [o] * n, rgb)
    cam = Camera(40.0, 40.0, 24.5, 16.5, 48, 32)  # pixel (16, 24) centre on the axis
    out = rasterize(g, cam, backend="torch")
    c = out.rgb[:, 16, 24]
    # After two Gaussians T = 0.015² = 2.25e-4; the third would leave 3.4e-6 < 1e-4, so it and all
    # later (green) ones are excluded.
    assert float(c[0]) == pytest.approx(o + (1 - o) * o, abs=1e-5)
    assert float(c[1]) == 0.0
    assert float(out.alpha[16, 24]) == pytest.approx(1 - (1 - o) ** 2, abs=1e-6)


def test_empty_gaussians_render_background():
    g = Gaussians.empty(sh_degree=3)
    bg = torch.tensor([0.3, 0.2, 0.1])
    out = rasterize(g, axis_camera(), background=bg, backend="torch")
    assert torch.equal(out.rgb, bg[:, None, None].expand(3, 32, 48))
    assert float(out.alpha.abs().max()) == 0.0


def test_nan_parameters_raise():
    g = random_scene(5, np.random.default_rng(1))
    g.means[2, 1] = float("nan")
    with pytest.raises(ValueError, match="means"):
        rasterize(g, axis_camera(), backend="torch")


def test_zero_focal_length_is_rejected():
    with pytest.raises(ValueError, match="focal"):
        Camera(0.0, 10.0, 5, 5, 10, 10)


def test_extra_stream_with_full_opacity_matches_colour_alpha():
    rng = np.random.default_rng(2)
    g = random_scene(20, rng).with_change(0, value=1.0, opacity=0.5)
    g.change_opacity_logits = g.opacity_logits.clone()
    cam = axis_camera()
    out = rasterize(g, cam, extra={"change": change_stream(g, cam)}, backend="torch")
    # Same opacities and value 1 everywhere: the change image equals the colour stream's alpha.
    torch.testing.assert_close(out.extra["change"][0], out.alpha, atol=1e-6, rtol=0)
    torch.testing.assert_close(out.extra_alpha["change"], out.alpha, atol=1e-6, rtol=0)


def test_more_than_one_extra_stream_is_rejected():
    g = random_scene(4, np.random.default_rng(3))
    s = Stream(torch.zeros(4, 1), torch.zeros(4))
    with pytest.raises(ValueError, match="one extra stream"):
        rasterize(g, axis_camera(), extra={"a": s, "b": s}, backend="torch")


@pytest.mark.parametrize("target", ["rgb", "alpha", "depth", "change"])
def test_gradcheck_every_input(target):
    rng = np.random.default_rng(4)
    base = gaussians_at(
        [[0.1, 0.05, 3.0], [-0.2, 0.1, 3.5], [0.15, -0.1, 4.0]],
        [[0.08, 0.05, 0.06], [0.1, 0.07, 0.05], [0.06, 0.09, 0.08]],
        [0.6, 0.5, 0.7], rng.uniform(0.2, 0.8, (3, 3)), rng.normal(size=(3, 4)), dtype=torch.float64, sh_degree=1,
    ).with_change(1, value=0.4, opacity=0.3)
    base.sh_rest.normal_(0, 0.1)
    base.change.normal_(0, 0.2)
    cam = axis_camera(width=20, height=14, f=30.0)
    names = list(base.tensors())
    inputs = [t.detach().clone().requires_grad_(True) for t in base.tensors().values()]

    def fn(*tensors):
        g = Gaussians(**dict(zip(names, tensors)))
        out = rasterize(g, cam, background=torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64),
                        extra={"change": change_stream(g, cam)}, backend="torch")
        return {"rgb": out.rgb, "alpha": out.alpha, "depth": out.depth, "change": out.extra["change"]}[target]

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_means2d_gradient_is_exposed():
    g = random_scene(10, np.random.default_rng(5))
    g.means.requires_grad_(True)
    out = rasterize(g, axis_camera(), backend="torch")
    out.rgb.sum().backward()
    assert out.means2d.grad is not None and out.means2d.grad.shape == (10, 2)
    assert float(out.means2d.grad[out.radii > 0].abs().sum()) > 0


def _frozen_geometry_render(g, cam, backend, geometry, rgb):
    """Outputs and gradients of a change-stream render whose colours and change channels train."""
    tensors = {k: v.detach().clone().requires_grad_(k.startswith(("sh_", "change", "opacity")))
               for k, v in g.tensors().items()}
    model = Gaussians(**tensors)
    out = rasterize(model, cam, extra={"change": change_stream(model, cam)}, rgb=rgb, backend=backend,
                    geometry=geometry)
    loss = (out.extra["change"] ** 2).sum() + out.extra_alpha["change"].sum()
    if rgb:
        loss = loss + (out.rgb ** 2).sum() + out.alpha.sum() + out.depth.sum()
    loss.backward()
    images = [out.extra["change"]] + ([out.rgb, out.alpha, out.depth] if rgb else [])
    return images + [t.grad for t in tensors.values() if t.grad is not None]


@pytest.mark.parametrize("backend", ["torch", "numba"])
@pytest.mark.parametrize("rgb", [True, False])
def test_view_geometry_renders_and_differentiates_as_without(backend, rgb):
    g = random_scene(60, np.random.default_rng(7)).with_change(0, value=0.4, opacity=0.3)
    cam = axis_camera(width=45, height=37)
    geometry = project_view(g, cam, backend=backend)
    reused = _frozen_geometry_render(g, cam, backend, geometry, rgb)
    fresh = _frozen_geometry_render(g, cam, backend, None, rgb)
    assert len(reused) == len(fresh) >= (1 + 3 * rgb) + 2  # the images, and at least the change channels' grads
    for a, b in zip(reused, fresh):
        assert torch.equal(a, b)


def test_view_geometry_refuses_what_it_was_not_projected_for():
    g = random_scene(30, np.random.default_rng(8))
    cam = axis_camera()
    geometry = project_view(g, cam, backend="torch")
    with pytest.raises(ValueError, match="48x32 camera, camera 'axis' is 40x32"):
        rasterize(g, axis_camera(width=40), geometry=geometry, backend="torch")
    with pytest.raises(ValueError, match="holds 30 Gaussians, the model 20"):
        rasterize(random_scene(20, np.random.default_rng(8)), cam, geometry=geometry, backend="torch")
    g.means.requires_grad_(True)
    with pytest.raises(ValueError, match="frozen geometry, but means require a gradient"):
        rasterize(g, cam, geometry=geometry, backend="torch")


def test_view_geometries_project_each_key_once(monkeypatch):
    import splatkit.raster as raster

    g = random_scene(30, np.random.default_rng(9))
    near, wide = axis_camera(), axis_camera(width=40)
    calls = []
    monkeypatch.setattr(raster, "project_view", lambda *a, **k: calls.append(a[1].width) or project_view(*a, **k))
    geometries = ViewGeometries("torch")
    first = geometries.get("near", g, near)
    assert geometries.get("near", g, near) is first and calls == [48]
    other = geometries.get("wide", g, wide)
    assert calls == [48, 40] and other.width == 40
    expected = project_view(g, near, backend="torch")
    assert torch.equal(first.bins.gaussian_ids, expected.bins.gaussian_ids)
    assert torch.equal(first.projected.means2d, expected.projected.means2d)
