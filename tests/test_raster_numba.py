"""The numba rasterizer against the torch reference: forward values, gradients, gradcheck.

Forward parity is checked in float32 (the production dtype) at 1e-5; gradient parity for every
Gaussian parameter in float64, where both backends are exact up to rounding and the 1e-4 relative
/ 1e-6 absolute bound has no float32 noise to hide behind, and in float32 against the gradients'
scale. The scenes mix on-screen, off-screen, behind-camera, degenerate-thin and saturating
(T < 1e-4 stop) Gaussians on image sizes not divisible by the 16-pixel tile.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from splatkit import Camera, Gaussians
from splatkit.raster import change_stream, numba_backend, rasterize, resolve_backend, torch_backend
from splatkit.raster.projection import Projected, TileBins, bin_gaussians, project_gaussians

PARAMS = ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest",
          "change", "change_opacity_logits")


def scene(n=300, width=45, height=29, *, seed=0, dtype=torch.float32, stack=True):
    """Random Gaussians before a camera at the origin looking down +z, with every awkward case.

    A quarter of the Gaussians sit off-screen, a few behind the camera, some are needle-thin (one
    scale ~1e-6) and, with ``stack``, a pile of nearly opaque ones in the middle drives pixels
    below T = 1e-4.
    """
    gen = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.rand(*s, generator=gen, dtype=torch.float64)  # noqa: E731
    randn = lambda *s: torch.randn(*s, generator=gen, dtype=torch.float64)  # noqa: E731
    z = 2.0 + 4.0 * rand(n)
    xy = (rand(n, 2) - 0.5) * torch.tensor([width, height]) / 30.0 * z[:, None]
    means = torch.cat([xy, z[:, None]], 1)
    means[: n // 4, :2] *= 3.0  # off-screen (some partly visible)
    means[n // 4 : n // 4 + 5, 2] = -1.0 - rand(5)  # behind the camera
    log_scales = torch.log(0.02 + 0.15 * rand(n, 3))
    log_scales[n // 4 + 5 : n // 4 + 25, 0] = np.log(1e-6)  # degenerate-thin
    opacity_logits = 2.0 * randn(n)
    if stack:
        k = slice(n - 30, n)
        means[k] = torch.tensor([0.1, -0.05, 3.0]) + 0.05 * randn(30, 3)
        log_scales[k] = np.log(0.3)
        opacity_logits[k] = 6.0
    g = Gaussians(
        means=means, log_scales=log_scales, quats=randn(n, 4), opacity_logits=opacity_logits,
        sh_dc=randn(n, 3), sh_rest=0.3 * randn(n, 3, 3),
        change=randn(n, 1), change_opacity_logits=randn(n) - 0.5,
    )
    g = Gaussians(**{k: v.to(dtype) for k, v in g.tensors().items()})
    return g, Camera(30.0, 30.0, width / 2 + 0.3, height / 2 - 0.2, width, height, np.eye(3), np.zeros(3))


def render(g, cam, backend, extra=True, background=(0.2, 0.5, 0.1)):
    g = g.detach()
    for t in g.tensors().values():
        t.requires_grad_(True)
    streams = {"change": change_stream(g, cam)} if extra else None
    bg = torch.tensor(background, dtype=g.means.dtype)
    return g, rasterize(g, cam, background=bg, extra=streams, backend=backend)


def random_loss(out, seed=1):
    """Σ of every output times a fixed random upstream gradient."""
    gen = torch.Generator().manual_seed(seed)
    terms = [out.rgb, out.alpha, out.depth, *out.extra.values(), *out.extra_alpha.values()]
    return sum((t * torch.randn(t.shape, generator=gen, dtype=t.dtype)).sum() for t in terms)


@pytest.mark.parametrize("extra", [True, False])
@pytest.mark.parametrize("size", [(45, 29), (16, 16), (33, 1)])
def test_forward_matches_torch_float32(extra, size):
    g, cam = scene(width=size[0], height=size[1])
    _, ref = render(g, cam, "torch", extra)
    _, out = render(g, cam, "numba", extra)
    assert ref.alpha.max() > 0.99  # the stack saturates some pixels
    for name in ("rgb", "alpha", "depth"):
        torch.testing.assert_close(getattr(out, name), getattr(ref, name), rtol=1e-5, atol=1e-5, msg=name)
    assert out.extra.keys() == ref.extra.keys()
    for key in ref.extra:
        torch.testing.assert_close(out.extra[key], ref.extra[key], rtol=0, atol=1e-5)
        torch.testing.assert_close(out.extra_alpha[key], ref.extra_alpha[key], rtol=0, atol=1e-5)


def test_raw_composite_matches_torch_and_stops_early():
    """The raw outputs (accumulated depth included) at 1e-5, on a scene where pixels do stop."""
    g, cam = scene(n=400, width=37, height=23, seed=3)
    viewmat = torch.tensor(cam.world_to_camera, dtype=torch.float32)
    K = torch.tensor(cam.K, dtype=torch.float32)
    with torch.no_grad():
        p = project_gaussians(g.means, g.quats, g.scales, viewmat, K, cam.width, cam.height)
        bins = bin_gaussians(p, cam.width, cam.height)
        colors = torch.cat([torch.rand(len(g), 3), p.depths[:, None]], 1)
        bg = torch.tensor([0.1, 0.2, 0.3, 0.0])
        args = (p.means2d, p.conics, g.opacities, colors, bins, cam.width, cam.height, bg,
                torch.rand(len(g), 2), torch.sigmoid(g.change_opacity_logits))
        ref = torch_backend.composite(*args)
        out = numba_backend.composite(*args)
    assert float((1 - ref[1]).min()) < 1e-3  # some pixels reach the T < 1e-4 stop
    for r, o in zip(ref, out):
        assert r.shape == o.shape and o.dtype == r.dtype
        torch.testing.assert_close(o, r, rtol=0, atol=1e-5)


def test_empty_inputs():
    cam = Camera(30.0, 30.0, 10.0, 8.0, 21, 17)
    bg = torch.tensor([0.3, 0.6, 0.9, 0.0])
    # no Gaussians at all
    bins = TileBins(torch.zeros(0, dtype=torch.long), torch.zeros(2 * 2 + 1, dtype=torch.long), 2, 2)
    z = torch.zeros
    image, alpha, extra, extra_alpha = numba_backend.composite(z(0, 2), z(0, 3), z(0), z(0, 4), bins, 21, 17,
                                                               bg)
    assert extra is None and extra_alpha is None
    torch.testing.assert_close(image, bg.expand(17, 21, 4))
    torch.testing.assert_close(alpha, z(17, 21))
    # Gaussians that are all culled (behind the camera): through the front door, with gradients
    g, _ = scene(n=20, width=21, height=17, stack=False)
    g.means[:, 2] = -2.0
    g, out = render(g, cam, "numba")
    assert int(out.radii.sum()) == 0
    torch.testing.assert_close(out.rgb, torch.tensor([0.2, 0.5, 0.1])[:, None, None].expand(3, 17, 21))
    random_loss(out).backward()
    assert all(float(t.grad.abs().max()) == 0.0 for t in g.tensors().values())
    # and the empty set
    empty = Gaussians.empty(sh_degree=1).with_change()
    torch.testing.assert_close(rasterize(empty, cam, backend="numba").alpha, z(17, 21))


def both_backends_gradients(seed, dtype, extra=True):
    """The torch reference's and the numba backend's renders of one scene after the same random loss's backward:
    ``(g_ref, ref), (g_out, out)``, the Gaussians (with their ``.grad``) and the outputs of each."""
    g, cam = scene(n=250, width=37, height=26, seed=seed, dtype=dtype)
    rendered = [render(g, cam, backend, extra) for backend in ("torch", "numba")]
    for _, out in rendered:
        random_loss(out).backward()
    return rendered


@pytest.mark.parametrize("extra", [True, False])
def test_gradients_match_torch_float64(extra):
    (g_ref, ref), (g_out, out) = both_backends_gradients(5, torch.float64, extra)
    names = PARAMS if extra else PARAMS[:6]
    for name in names:
        expect, got = getattr(g_ref, name).grad, getattr(g_out, name).grad
        assert float(expect.abs().max()) > 0, name
        torch.testing.assert_close(got, expect, rtol=1e-4, atol=1e-6, msg=name)
    if not extra:
        assert g_out.change.grad is None or float(g_out.change.grad.abs().max()) == 0.0
    torch.testing.assert_close(out.means2d.grad, ref.means2d.grad, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("seed", [5, 41])
def test_float64_gradients_agree_to_rounding(seed):
    """The backward (compiled with fast-math: its float64 sums reordered and contracted) stays within
    rounding of the reference: every gradient within 1e-12 of its own largest entry (measured ~1e-15)."""
    (g_ref, _), (g_out, _) = both_backends_gradients(seed, torch.float64)
    for name in PARAMS:
        expect, got = getattr(g_ref, name).grad, getattr(g_out, name).grad
        scale = float(expect.abs().max())
        assert scale > 0, name
        assert float((got - expect).abs().max()) <= 1e-12 * scale, name


def test_gradients_match_torch_float32():
    """The production dtype: equal up to float32 rounding, measured against each gradient's scale."""
    (g_ref, _), (g_out, _) = both_backends_gradients(6, torch.float32)
    for name in PARAMS:
        expect, got = getattr(g_ref, name).grad, getattr(g_out, name).grad
        scale = float(expect.abs().max())
        torch.testing.assert_close(got, expect, rtol=1e-3, atol=1e-4 * scale, msg=name)


def test_gradcheck_raw_composite_float64():
    gen = torch.Generator().manual_seed(0)
    n, width, height = 5, 19, 17
    d = dict(dtype=torch.float64)
    means2d = torch.tensor([[4.0, 5.0], [10.3, 8.2], [15.1, 3.3], [8.0, 12.5], [3.2, 14.0]], **d)
    L = torch.rand(n, 2, 2, generator=gen, **d) * 0.3 + torch.eye(2, **d) * 0.25
    cov_inv = L @ L.transpose(1, 2) + 0.02 * torch.eye(2, **d)
    conics = torch.stack([cov_inv[:, 0, 0], cov_inv[:, 0, 1], cov_inv[:, 1, 1]], 1)
    opacities = torch.tensor([0.7, 0.5, 0.9, 0.6, 0.4], **d)
    colors = torch.rand(n, 4, generator=gen, **d)
    extra_values = torch.rand(n, 2, generator=gen, **d)
    extra_opacities = torch.tensor([0.3, 0.8, 0.2, 0.5, 0.6], **d)
    radii = torch.full((n,), 9, dtype=torch.int32)
    from splatkit.raster.projection import Projected

    bins = bin_gaussians(Projected(means2d, conics, torch.arange(n, **d), radii), width, height)
    background = torch.tensor([0.1, 0.2, 0.3, 0.0], **d)
    inputs = [t.clone().requires_grad_(True) for t in (means2d, conics, opacities, colors, background,
                                                        extra_values, extra_opacities)]

    def fn(m, c, o, col, bg, ev, eo):
        return numba_backend.composite(m, c, o, col, bins, width, height, bg, ev, eo)

    # fast mode checks random projections of the Jacobian: all inputs and outputs at once, cheaply
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_backward_is_deterministic():
    g, cam = scene(n=200, seed=7)
    grads = []
    for _ in range(2):
        g2, out = render(g, cam, "numba")
        random_loss(out).backward()
        grads.append(torch.cat([t.grad.flatten() for t in g2.tensors().values()]))
    assert torch.equal(grads[0], grads[1])


def test_auto_picks_numba_on_cpu(monkeypatch):
    monkeypatch.delenv("SPLATKIT_RASTER_BACKEND", raising=False)
    assert resolve_backend("auto", torch.device("cpu")) == "numba"
    monkeypatch.setenv("SPLATKIT_RASTER_BACKEND", "torch")
    assert resolve_backend("auto", torch.device("cpu")) == "torch"


def test_rejects_other_devices_and_dtypes():
    bins = TileBins(torch.zeros(0, dtype=torch.long), torch.zeros(2, dtype=torch.long), 1, 1)
    z = torch.zeros
    with pytest.raises(ValueError, match="float32 or float64"):
        numba_backend.composite(z(0, 2, dtype=torch.float16), z(0, 3), z(0), z(0, 4), bins, 4, 4, z(4))


@pytest.mark.parametrize("size", [(45, 29), (16, 16), (33, 1), (240, 135)])
def test_numba_binning_equals_torch_binning(size):
    """Identical intersections, order and tile ranges, ties in depth included."""
    g, cam = scene(n=600, width=size[0], height=size[1], seed=11)
    with torch.no_grad():
        g.means[100:140, 2] = 3.0  # exact depth ties (the stable order decides)
        viewmat = torch.tensor(cam.world_to_camera, dtype=torch.float32)
        K = torch.tensor(cam.K, dtype=torch.float32)
        p = project_gaussians(g.means, g.quats, g.scales, viewmat, K, cam.width, cam.height)
    ref = bin_gaussians(p, cam.width, cam.height)
    out = numba_backend.bin_gaussians(p, cam.width, cam.height)
    assert (out.tiles_x, out.tiles_y) == (ref.tiles_x, ref.tiles_y)
    assert len(ref.gaussian_ids) > len(g) // 2
    assert torch.equal(out.tile_ranges, ref.tile_ranges)
    assert torch.equal(out.gaussian_ids, ref.gaussian_ids)
    # nothing visible
    p.radii.zero_()
    out, ref = numba_backend.bin_gaussians(p, cam.width, cam.height), bin_gaussians(p, cam.width, cam.height)
    assert len(out.gaussian_ids) == 0 and torch.equal(out.tile_ranges, ref.tile_ranges)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_depth_order_is_torchs_stable_order(dtype):
    """Ties, signed zeros, infinities and NaNs (of both signs) land where torch's stable sort puts them."""
    rng = np.random.default_rng(5)
    specials = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, -np.nan, 3.0, -3.0])
    cases = [rng.normal(4.0, 3.0, 2000), rng.integers(-4, 4, 2000).astype(float), rng.uniform(1.0, 1.01, 2000),
             rng.choice(specials, 500), np.zeros(0), np.array([2.0])]
    mixed = rng.normal(4.0, 3.0, 1000)
    mixed[rng.integers(0, 1000, 200)] = rng.choice(specials, 200)
    for depths in (*cases, mixed):
        depths = depths.astype(dtype)
        expected = torch.sort(torch.from_numpy(depths), stable=True).indices.numpy()
        np.testing.assert_array_equal(numba_backend.depth_order(depths), expected)


def test_span_of_an_infinite_or_huge_extent_is_the_whole_range():
    """A degenerate conic gets the whole tile (its pixels' own tests decide), not an overflowed empty range."""
    assert numba_backend._span(5.0 - np.inf, 5.0 + np.inf, 16, 16) == (0, 16)
    assert numba_backend._span(-1e30, 1e30, 32, 13) == (0, 13)
    assert numba_backend._span(3.2, 7.9, 0, 16) == (3, 8)  # centres 3.5 .. 7.5
    assert numba_backend._span(20.0, 30.0, 0, 16)[0] >= 16  # empty, right of the range


def test_two_renders_before_one_backward_keep_their_own_saved_state():
    """Each forward keeps its own saved falloffs: two renders of one model, one backward, as torch's."""
    g, cam = scene(n=200, seed=21, dtype=torch.float64)
    cam2 = Camera(28.0, 31.0, 20.0, 12.0, 41, 27, np.eye(3), np.array([0.05, -0.02, 0.1]))
    grads = {}
    for backend in ("torch", "numba"):
        gg = g.detach()
        for t in gg.tensors().values():
            t.requires_grad_(True)
        outs = [rasterize(gg, c, extra={"change": change_stream(gg, c)}, backend=backend) for c in (cam, cam2)]
        (random_loss(outs[0], seed=2) + random_loss(outs[1], seed=3)).backward()
        grads[backend] = {k: v.grad for k, v in gg.tensors().items()}
    for name, ref in grads["torch"].items():
        torch.testing.assert_close(grads["numba"][name], ref, rtol=1e-4, atol=1e-6, msg=name)


def test_backward_reuses_its_buffer_without_stale_values():
    """A big scene's backward, then a small one's: the reused gradient buffer must not leak rows."""
    big, cam_big = scene(n=500, seed=12)
    g_big, out = render(big, cam_big, "numba")
    random_loss(out).backward()
    small, cam = scene(n=120, width=37, height=26, seed=13, dtype=torch.float64)
    g_ref, ref = render(small, cam, "torch")
    g_out, out = render(small, cam, "numba")
    random_loss(ref).backward()
    random_loss(out).backward()
    for name in PARAMS:
        torch.testing.assert_close(getattr(g_out, name).grad, getattr(g_ref, name).grad, rtol=1e-4, atol=1e-6)


def test_check_finite_can_be_skipped():
    g, cam = scene(n=50, seed=14)
    with torch.no_grad():
        g.means[3, 0] = float("nan")
    with pytest.raises(ValueError, match="means"):
        rasterize(g, cam, backend="numba")
    rasterize(g, cam, backend="numba", check_finite=False)  # the caller vouches for its input


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_fused_projection_and_sh_match_torch_autograd_float64(degree):
    """numba_project's forward and hand-written backward against autograd through the torch reference,
    every Gaussian included (culled, behind-camera, off-screen, needle-thin, clamped Jacobian)."""
    from dataclasses import replace as dc_replace

    from splatkit.raster import camera_tensors, numba_project, view_directions
    from splatkit.raster.sh import eval_sh

    g, cam = scene(n=300, seed=20 + degree, dtype=torch.float64)
    gen = torch.Generator().manual_seed(degree)
    g = dc_replace(g, sh_rest=0.3 * torch.randn(300, 15, 3, generator=gen, dtype=torch.float64))
    viewmat, K, center = camera_tensors(cam, "cpu", torch.float64)
    results = []
    for fused in (False, True):
        ts = {k: v.detach().clone().requires_grad_() for k, v in g.tensors().items()}
        scales = torch.exp(ts["log_scales"])
        project = numba_project.project_gaussians if fused else project_gaussians
        p = project(ts["means"], ts["quats"], scales, viewmat, K, cam.width, cam.height)
        if fused:
            col = numba_project.sh_colors(degree, ts["sh_dc"], ts["sh_rest"], ts["means"], center)
        else:
            col = eval_sh(degree, torch.cat([ts["sh_dc"][:, None], ts["sh_rest"]], 1),
                          view_directions(ts["means"], center))
        gen = torch.Generator().manual_seed(7)
        # Rows 0, 3, 6, ... get no upstream gradient (not rendered: the backward kernels skip them);
        # rows 1, 4, 7, ... none into their colour and depth, rows 2, 5, 8, ... none into one colour
        # channel and the mean (those two are still computed).
        rows = torch.arange(300)[:, None] % 3
        weights = {"means2d": rows.ne(0).expand(-1, 2) & torch.tensor([[True, False]]).logical_or(rows.ne(2)),
                   "conics": rows.ne(0).expand(-1, 3), "depths": rows.eq(2)[:, 0],
                   "col": rows.eq(2) & torch.tensor([[False, True, True]])}
        outputs = {"means2d": p.means2d, "conics": p.conics, "depths": p.depths, "col": col}
        loss = sum((t * torch.randn(t.shape, generator=gen, dtype=t.dtype) * weights[k]).sum()
                   for k, t in outputs.items())
        loss.backward()
        results.append((p, col, {k: ts[k].grad for k in ("means", "log_scales", "quats", "sh_dc", "sh_rest")}))
    (pr, cr, gr), (pn, cn, gn) = results
    assert torch.equal(pr.radii, pn.radii)
    for a, b in ((pr.means2d, pn.means2d), (pr.conics, pn.conics), (pr.depths, pn.depths), (cr, cn)):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-10)
    for name in gr:
        torch.testing.assert_close(gn[name], gr[name], rtol=1e-8, atol=1e-10, msg=name)
    for name in ("means", "log_scales", "quats", "sh_dc", "sh_rest"):
        assert not gn[name][0::3].any(), name  # skipped rows: exact zeros
    assert not gn["sh_dc"][1::3].any() and gn["means"][1::3].abs().sum() > 0 and gn["sh_dc"][2::3].abs().sum() > 0


def test_fused_projection_gradcheck():
    from splatkit.raster import numba_project

    g, cam = scene(n=12, seed=30, dtype=torch.float64, stack=False)
    viewmat, K, center = (torch.tensor(cam.world_to_camera), torch.tensor(cam.K), torch.zeros(3, dtype=torch.float64))

    def fn(means, quats, scales, dc, rest):
        p = numba_project.project_gaussians(means, quats, scales, viewmat, K, cam.width, cam.height)
        return p.means2d, p.conics, p.depths, numba_project.sh_colors(1, dc, rest, means, center)

    inputs = [t.detach().clone().requires_grad_() for t in (g.means, g.quats, g.scales, g.sh_dc, g.sh_rest)]
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_projection_rows_do_not_depend_on_their_block(dtype):
    """The projection runs in blocks of ``_BLOCK`` Gaussians: any leading subset of the model (blocks
    falling at other Gaussians, a partial last block) gives the same rows, bit for bit, forward and
    backward."""
    from splatkit.raster import numba_project

    n = 3 * numba_project._BLOCK + 5
    g, cam = scene(n=n, seed=32, dtype=dtype, stack=False)
    viewmat, K = torch.tensor(cam.world_to_camera, dtype=dtype), torch.tensor(cam.K, dtype=dtype)
    gen = torch.Generator().manual_seed(3)
    upstream = [torch.randn(n, 2, generator=gen, dtype=dtype), torch.randn(n, 3, generator=gen, dtype=dtype),
                torch.randn(n, generator=gen, dtype=dtype)]

    def project(count):
        inputs = [t[:count].detach().clone().requires_grad_() for t in (g.means, g.quats, g.scales)]
        p = numba_project.project_gaussians(*inputs, viewmat, K, cam.width, cam.height)
        loss = sum((out * up[:count]).sum() for out, up in zip((p.means2d, p.conics, p.depths), upstream))
        loss.backward()
        return [p.means2d, p.conics, p.depths, p.radii] + [t.grad for t in inputs]

    full = project(n)
    assert (full[3] > 0).sum() > n // 2  # most Gaussians are on screen: the rows are not trivial
    for count in (1, numba_project._BLOCK - 1, numba_project._BLOCK + 1, 2 * numba_project._BLOCK):
        for part, whole in zip(project(count), full):
            assert torch.equal(part, whole[:count]), count


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("degree", [0, 1, 3])
def test_fused_sh_rows_do_not_depend_on_their_block(dtype, degree):
    """The SH colours run in blocks of ``_BLOCK`` Gaussians with each lane's sums in a fixed order: any
    leading subset gives the same colours and gradients, bit for bit, including clamped channels and
    Gaussians with a zero upstream gradient."""
    from splatkit.raster import numba_project

    n = 3 * numba_project._BLOCK + 5
    gen = torch.Generator().manual_seed(4)
    means, dc = torch.randn(n, 3, generator=gen, dtype=dtype), torch.randn(n, 3, generator=gen, dtype=dtype)
    rest = 0.3 * torch.randn(n, 15, 3, generator=gen, dtype=dtype)  # degree 3's coefficients
    center = torch.tensor([0.3, -0.2, -0.1], dtype=torch.float64)
    upstream = torch.randn(n, 3, generator=gen, dtype=dtype)
    upstream[::7] = 0.0  # not rendered in this view

    def colours(count):
        inputs = [t[:count].detach().clone().requires_grad_() for t in (dc, rest, means)]
        out = numba_project.sh_colors(degree, inputs[0], inputs[1], inputs[2], center)
        (out * upstream[:count]).sum().backward()
        return [out] + [t.grad for t in inputs]

    full = colours(n)
    assert (full[0] == 0).any() and (full[0] > 0).float().mean() > 0.3  # both sides of the clamp
    for count in (1, numba_project._BLOCK - 1, numba_project._BLOCK + 1, 2 * numba_project._BLOCK):
        for part, whole in zip(colours(count), full):
            assert torch.equal(part, whole[:count]), count


def test_fused_sh_evaluates_rgb_only():
    from splatkit.raster import numba_project

    g, _ = scene(n=6, seed=31, stack=False)
    with pytest.raises(ValueError, match=r"RGB \(3 channels\), got 1"):
        numba_project.sh_colors(1, g.sh_dc[:, :1], g.sh_rest[..., :1], g.means, torch.zeros(3))


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_extra_stream_alone_equals_the_full_render(backend):
    """``rgb=False`` composites the change stream alone: same values and gradients as in the full pass
    (the change stream has its own transmittance, so the RGB stream never influences it), float64."""
    g, cam = scene(n=300, seed=40, dtype=torch.float64)
    results = []
    for rgb in (True, False):
        g2 = g.detach()
        for t in g2.tensors().values():
            t.requires_grad_(True)
        out = rasterize(g2, cam, extra={"change": change_stream(g2, cam)}, backend=backend, rgb=rgb)
        gen = torch.Generator().manual_seed(3)
        loss = sum((t * torch.randn(t.shape, generator=gen, dtype=t.dtype)).sum()
                   for t in (out.extra["change"], out.extra_alpha["change"]))
        loss.backward()
        results.append((out, {k: t.grad for k, t in g2.tensors().items()}))
    (full, g_full), (alone, g_alone) = results
    assert alone.rgb is None and alone.alpha is None and alone.depth is None
    assert torch.equal(alone.extra["change"], full.extra["change"])
    assert torch.equal(alone.extra_alpha["change"], full.extra_alpha["change"])
    assert full.extra_alpha["change"].max() > 0.5  # the stream is not trivially empty
    for name in ("change", "change_opacity_logits", "means", "log_scales", "quats", "opacity_logits"):
        a, b = g_full[name], g_alone[name]
        if a is None or b is None:
            assert (a is None or not a.any()) and (b is None or not b.any()), name
        else:
            torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-12, msg=name)
    with pytest.raises(ValueError, match="rgb=False"):
        rasterize(g, cam, backend=backend, rgb=False)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_leaving_out_depth_changes_no_bit_of_the_rest(backend, dtype):
    """``depth=False`` (training) composites three colour channels instead of four: the colour, alpha
    and change images and every gradient of a loss that does not read depth are the same bits in the
    numba backend (each channel its own sums); the torch reference's batched products round with the
    channel count, so there they agree to rounding."""
    g, cam = scene(n=300, seed=42, dtype=dtype)
    results = []
    for depth in (True, False):
        g2 = g.detach()
        for t in g2.tensors().values():
            t.requires_grad_(True)
        out = rasterize(g2, cam, background=torch.tensor((0.2, 0.5, 0.1), dtype=dtype),
                        extra={"change": change_stream(g2, cam)}, backend=backend, depth=depth)
        gen = torch.Generator().manual_seed(5)
        loss = sum((t * torch.randn(t.shape, generator=gen, dtype=t.dtype)).sum()
                   for t in (out.rgb, out.alpha, out.extra["change"], out.extra_alpha["change"]))
        loss.backward()
        results.append((out, {k: t.grad for k, t in g2.tensors().items()}))
    (full, g_full), (lean, g_lean) = results
    tol = dict(rtol=0.0, atol=0.0) if backend == "numba" else dict(rtol=1e-5 if dtype == torch.float32 else 1e-12,
                                                                      atol=1e-7 if dtype == torch.float32 else 1e-14)
    assert full.depth is not None and lean.depth is None
    assert torch.equal(lean.radii, full.radii)
    pairs = [(lean.rgb, full.rgb), (lean.alpha, full.alpha), (lean.means2d, full.means2d),
             (lean.extra["change"], full.extra["change"]), (lean.extra_alpha["change"], full.extra_alpha["change"])]
    pairs += [(g_lean[name], g_full[name]) for name in PARAMS]
    assert all(float(g_full[name].abs().max()) > 0 for name in PARAMS)
    for k, (a, b) in enumerate(pairs):
        torch.testing.assert_close(a, b, **tol, msg=f"output or gradient {k}")
    empty = rasterize(g.subset(torch.zeros(len(g), dtype=torch.bool)), cam, backend=backend, depth=False)
    assert empty.depth is None and empty.rgb is not None


def test_change_only_backward_skips_geometry_with_equal_gradients():
    """Only the change channels train (the fine-tune): the backward leaves out the geometry gradient,
    and the change gradients equal those of a backward that computes everything, bit for bit."""
    g, cam = scene(n=300, seed=41, dtype=torch.float64)
    results = []
    for change_only in (False, True):
        g2 = g.detach()
        for name, t in g2.tensors().items():
            t.requires_grad_(not change_only or name.startswith("change"))
        out = rasterize(g2, cam, extra={"change": change_stream(g2, cam)}, backend="numba", rgb=False)
        assert out.means2d.requires_grad is not change_only
        gen = torch.Generator().manual_seed(4)
        loss = sum((t * torch.randn(t.shape, generator=gen, dtype=t.dtype)).sum()
                   for t in (out.extra["change"], out.extra_alpha["change"]))
        loss.backward()
        results.append({k: t.grad for k, t in g2.tensors().items()})
    full, alone = results
    for name in ("change", "change_opacity_logits"):
        assert float(full[name].abs().max()) > 0, name
        assert torch.equal(alone[name], full[name]), name
    assert all(alone[name] is None for name in ("means", "log_scales", "quats", "opacity_logits"))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_walking_boxes_whole_or_by_row_spans_gives_identical_renders_and_gradients(monkeypatch, dtype):
    """SPAN_MIN_WIDTH only prunes: every box walked whole, none, or the default, bit for bit the same."""
    from splatkit.raster import numba_backend

    g, cam = scene(n=400, width=70, height=45, seed=31, dtype=dtype)
    with torch.no_grad():
        g.log_scales[:100] += 1.5  # boxes wider than the threshold in every tile they touch
    results = []
    for width in (numba_backend.SPAN_MIN_WIDTH, 0, 10**6):
        monkeypatch.setattr(numba_backend, "SPAN_MIN_WIDTH", width)
        gg, out = render(g, cam, "numba")
        random_loss(out).backward()
        results.append([out.rgb, out.alpha, *out.extra.values()] + [getattr(gg, n).grad for n in PARAMS])
    for other in results[1:]:
        for a, b in zip(results[0], other):
            assert torch.equal(a, b)


def _all_intersections(gids, tile_ranges, tiles_x, width, height, boxes):
    """The bins as they are, dead intersections included (each with the cells of its tile box, maybe 0)."""
    cells = np.zeros(gids.shape[0] + 1, np.int64)
    for tile in range(tile_ranges.shape[0] - 1):
        tx0, ty0, tw, th = numba_backend._tile_origin(tile, tiles_x, width, height)
        for k in range(tile_ranges[tile], tile_ranges[tile + 1]):
            y0, y1, x0, x1 = numba_backend._tile_box(boxes, gids[k], tx0, ty0, tw, th)
            cells[k + 1] = (y1 - y0) * (x1 - x0)
    return gids, tile_ranges, np.cumsum(cells)


def _render_change_stream(g, cam, rgb):
    """Outputs and every parameter's gradient of a render with the change stream (``rgb=False``: it alone)."""
    g = g.detach()
    for t in g.tensors().values():
        t.requires_grad_(True)
    out = rasterize(g, cam, extra={"change": change_stream(g, cam)}, backend="numba", rgb=rgb)
    terms = [out.extra["change"], out.extra_alpha["change"]] + ([out.rgb, out.alpha, out.depth] if rgb else [])
    gen = torch.Generator().manual_seed(1)
    sum((t * torch.randn(t.shape, generator=gen, dtype=t.dtype)).sum() for t in terms).backward()
    return terms + [getattr(g, n).grad for n in PARAMS if getattr(g, n).grad is not None]


@pytest.mark.parametrize("rgb", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dropping_dead_intersections_and_packing_change_no_bit(monkeypatch, dtype, rgb):
    """The kernels on the live intersections of Gaussians packed in first-seen order give the same renders
    and gradients, bit for bit, as on every intersection of the bins in the model's own order (with the
    RGB stream, and the change stream alone, whose boxes its own opacities bound)."""
    g, cam = scene(n=400, width=70, height=45, seed=32, dtype=dtype)
    with torch.no_grad():
        g.opacity_logits[:20] = -7.0  # below 1/255: seen nowhere, binned anyway
        g.opacity_logits[20:80] = -3.5  # the opacity bound cuts the box well inside the 3-sigma square
    dropped = []
    live = numba_backend._live_intersections

    def counting(gids, *args):
        result = live(gids, *args)
        dropped.append(gids.shape[0] - result[0].shape[0])
        return result

    results = []
    for keep_all in (False, True):
        if keep_all:
            monkeypatch.setattr(numba_backend, "_live_intersections", _all_intersections)
            monkeypatch.setattr(numba_backend, "_first_seen_order", lambda gids, n: (np.arange(n), gids))
        else:
            monkeypatch.setattr(numba_backend, "_live_intersections", counting)
        results.append(_render_change_stream(g, cam, rgb))
    assert dropped and dropped[0] > 0
    assert len(results[0]) == len(results[1]) >= 4
    for a, b in zip(*results):
        assert torch.equal(a, b)


@pytest.mark.parametrize("rgb", [True, False])
def test_the_backward_reads_only_falloffs_the_forward_wrote(monkeypatch, rgb):
    """A saved-falloff buffer that starts as NaN changes no bit: every cell the backward reads (a falloff
    or the -1 of a power out of range) was written by the forward of the same call."""
    g, cam = scene(n=400, width=70, height=45, seed=34, dtype=torch.float64)
    clean = _render_change_stream(g, cam, rgb)
    monkeypatch.setattr(numba_backend, "_falloff_buffer", lambda size, dtype: np.full(size, np.nan, dtype))
    poisoned = _render_change_stream(g, cam, rgb)
    for a, b in zip(clean, poisoned):
        assert torch.equal(a, b)


def test_storage_order_of_the_gaussians_changes_no_bit():
    """Permuted screen-space Gaussians composite to the same bits and get the permuted gradients, bit for bit.

    (On the raw composite: torch's own elementwise ops, such as ``sigmoid``, may round an element
    differently at another position of a vectorised loop.)"""
    g, cam = scene(n=300, seed=33)
    viewmat = torch.tensor(cam.world_to_camera, dtype=torch.float32)
    K = torch.tensor(cam.K, dtype=torch.float32)
    with torch.no_grad():
        p = project_gaussians(g.means, g.quats, g.scales, viewmat, K, cam.width, cam.height)
        colors = torch.cat([torch.rand(len(g), 3, generator=torch.Generator().manual_seed(5)), p.depths[:, None]], 1)
        inputs = (p.means2d, p.conics, g.opacities, colors, g.change, torch.sigmoid(g.change_opacity_logits))
    perm = torch.from_numpy(np.random.default_rng(0).permutation(len(g)))
    bg = torch.tensor([0.1, 0.2, 0.3, 0.0])
    results = []
    for order in (torch.arange(len(g)), perm):
        leaves = [t[order].clone().requires_grad_(True) for t in inputs]
        projected = Projected(leaves[0].detach(), leaves[1].detach(), p.depths[order], p.radii[order])
        bins = numba_backend.bin_gaussians(projected, cam.width, cam.height)
        m2d, conics, opacities, cols, x_values, x_opacities = leaves
        outs = numba_backend.composite(m2d, conics, opacities, cols, bins, cam.width, cam.height, bg,
                                       x_values, x_opacities)
        gen = torch.Generator().manual_seed(6)
        sum((t * torch.randn(t.shape, generator=gen)).sum() for t in outs).backward()
        results.append((outs, [t.grad for t in leaves]))
    (outs, grads), (outs_p, grads_p) = results
    assert float(outs[1].detach().max()) > 0.5
    for a, b in zip(outs, outs_p):
        assert torch.equal(a, b)
    for a, b in zip(grads, grads_p):
        assert torch.equal(a[perm], b)



@pytest.mark.parametrize("size", [(45, 29), (16, 16), (33, 1)])
def test_blend_weights_are_the_linear_map_from_colours_to_the_image(size):
    """``W @ colors + (1 - W.sum(1)) bg`` is the composited image; both backends give the same pairs and weights."""
    g, cam = scene(n=400, width=size[0], height=size[1], seed=3)
    viewmat = torch.tensor(cam.world_to_camera, dtype=torch.float32)
    K = torch.tensor(cam.K, dtype=torch.float32)
    with torch.no_grad():
        p = project_gaussians(g.means, g.quats, g.scales, viewmat, K, cam.width, cam.height)
        bins = bin_gaussians(p, cam.width, cam.height)
        colors, bg = torch.rand(len(g), 3, dtype=torch.float64), torch.tensor([0.1, 0.2, 0.3])
        image, alpha, _, _ = torch_backend.composite(p.means2d, p.conics, g.opacities, colors.float(), bins, cam.width,
                                                     cam.height, bg)
    triplets = {}
    for name, module in (("torch", torch_backend), ("numba", numba_backend)):
        pixels, gids, weights = module.blend_weights(p.means2d, p.conics, g.opacities, bins, cam.width, cam.height)
        assert weights.dtype == torch.float32 and bool((weights > 0).all())
        order = np.lexsort((gids.numpy(), pixels.numpy()))
        triplets[name] = pixels.numpy()[order], gids.numpy()[order], weights.numpy()[order]
        w = np.zeros((cam.width * cam.height, len(g)))
        np.add.at(w, (pixels.numpy(), gids.numpy()), weights.numpy())
        weight_sum = w.sum(1).reshape(cam.height, cam.width)
        linear = (w @ colors.numpy()).reshape(cam.height, cam.width, 3) + (1 - weight_sum)[..., None] * bg.numpy()
        np.testing.assert_allclose(linear, image.numpy(), atol=1e-5, err_msg=name)
        np.testing.assert_allclose(weight_sum, alpha.numpy(), atol=1e-5, err_msg=name)
    assert float(alpha.max()) > 0.99  # the stack saturates pixels: the early stop is in the weights
    (pr, gr, wr), (pn, gn, wn) = triplets["torch"], triplets["numba"]
    np.testing.assert_array_equal(pn, pr)
    np.testing.assert_array_equal(gn, gr)
    np.testing.assert_allclose(wn, wr, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_blend_weights_front_door_reproduces_the_render(backend):
    from splatkit.raster import blend_weights, camera_tensors, project_view, view_directions
    from splatkit.raster.sh import eval_sh

    g, cam = scene(width=37, height=23, seed=2)
    matrix = blend_weights(g, cam, backend=backend)
    assert matrix.shape == (cam.width * cam.height, len(g)) and matrix.dtype == np.float32
    _, _, center = camera_tensors(cam, "cpu", torch.float32)
    with torch.no_grad():
        colors = eval_sh(g.sh_degree, g.sh, view_directions(g.means, center)).numpy()
        rgb = rasterize(g, cam, backend=backend).rgb.numpy()
    np.testing.assert_allclose((matrix @ colors).T.reshape(3, cam.height, cam.width), rgb, atol=1e-5)
    reused = blend_weights(g, cam, backend=backend, geometry=project_view(g, cam, backend=backend))
    assert (reused != matrix).nnz == 0
    empty = blend_weights(Gaussians.empty(), cam, backend=backend)
    assert empty.shape == (cam.width * cam.height, 0) and empty.nnz == 0
