"""The 3DGS optimiser (Kerbl et al. 2023) with the change channels of MV-3DCD.

One loop serves every stage of the pipeline:

* reference fit: colours only (``TrainView.change_target`` is None);
* change fit: colours on the inference images plus the change stream on candidate masks;
* augmented fine-tune: ``train_colors=False`` (only c̃ and α̃ are optimised, no densification).

Densification follows 3DGS (:mod:`splatkit.densify`): the mean view-space gradient of each Gaussian,
accumulated over the views where it was visible, against ``densify_grad_threshold``.

Training runs on ``TrainConfig.device``: the Gaussians, images, targets, losses, densification
statistics and Adam state live there, and the fitted model comes back on the device the initial
Gaussians came from (so a CPU pipeline can ask for ``device="cuda"`` and read the result as before).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from tqdm.auto import tqdm

from splatkit.cameras import Camera, camera_extent
from splatkit.densify import DensifyStats, densify_and_prune, reset_opacities
from splatkit.errors import ConfigError
from splatkit.gaussians import Gaussians
from splatkit.losses import photometric_loss, psnr
from splatkit.raster import ViewGeometries, change_stream, rasterize, resolve_backend


@dataclass
class TrainConfig:
    """Optimiser settings; defaults are the 3DGS paper's (docs/DESIGN.md)."""

    iterations: int = 7000
    position_lr_init: float = 1.6e-4
    position_lr_final: float = 1.6e-6
    position_lr_steps: int = 30_000
    sh_lr: float = 2.5e-3
    opacity_lr: float = 0.05
    scaling_lr: float = 5e-3
    rotation_lr: float = 1e-3
    change_lr: float = 2.5e-3 / 20
    change_opacity_lr: float = 0.05
    lambda_dssim: float = 0.2
    densify: bool = True
    densify_from: int = 500
    densify_until: int = 15000
    densify_every: int = 100
    densify_grad_threshold: float = 2e-4
    percent_dense: float = 0.01
    opacity_reset_every: int = 3000
    prune_opacity: float = 0.005
    max_screen_size: float = 20.0
    max_world_size: float = 0.1
    sh_degree_every: int = 1000
    max_sh_degree: int = 3
    sh_degree_start: int = 0
    train_colors: bool = True
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # Densification stops growing the model beyond this count. Once it has limited a round, the
    # oversized-Gaussian pruning (screen > max_screen_size, world > max_world_size x extent) stops:
    # it relies on regrowth to replace what it removes, and a capped model cannot regrow (3DGS_ref,
    # Cantina, 120x68, budget 8160 Gaussians: 28.0 dB on the training views at step 2900, then 20.3 dB
    # at step 5000 with that pruning, 28.8 dB without; docs/DESIGN.md, "What the diagnostics taught").
    max_gaussians: int | None = None
    # Steps the model has already been trained with this schedule: the run takes steps
    # start_step + 1 .. start_step + iterations, so the position learning rate, the densification
    # window and the opacity resets continue where an earlier run stopped (the change stage
    # continues 3DGS_ref's schedule, as the authors' code resumes its checkpoint).
    start_step: int = 0
    seed: int = 0
    backend: str = "auto"
    # "cpu", "cuda" (or "cuda:N") or "auto" (CUDA when torch sees a GPU), see resolve_device.
    device: str = "cpu"


def resolve_device(name: str | torch.device) -> torch.device:
    """The torch device that a ``device`` setting means.

    Parameters
    ----------
    name : str or torch.device
        ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``"auto"`` (``"cuda"`` when ``torch.cuda.is_available()``,
        else ``"cpu"``).

    Raises
    ------
    ConfigError
        An unknown name, or CUDA asked for where torch has no CUDA device.
    """
    if isinstance(name, str) and name.strip().lower() == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name.strip().lower() if isinstance(name, str) else name)
    except (RuntimeError, TypeError, ValueError):
        raise ConfigError(f"device must be 'cpu', 'cuda', 'cuda:N' or 'auto'; got {name!r}") from None
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"device must be 'cpu', 'cuda', 'cuda:N' or 'auto'; got {name!r}")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device {name!r}: torch sees no CUDA device (torch {torch.__version__}, "
                              f"CUDA build: {torch.version.cuda or 'no'}); use device 'cpu' or 'auto', or install "
                              "a CUDA build of PyTorch on a machine with an NVIDIA GPU")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(f"device {name!r}: only {torch.cuda.device_count()} CUDA device(s) present")
    return device


@dataclass
class TrainView:
    """One training image.

    Attributes
    ----------
    camera : Camera
    image : (3, H, W) float32 in [0, 1]
    change_target : (H, W) float32 in [0, 1], optional
        Candidate change mask supervising the change stream.
    """

    camera: Camera
    image: torch.Tensor | None
    change_target: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> TrainView:
        """This view with its image and change target on ``device`` (the same object when they are there)."""
        image = None if self.image is None else self.image.to(device)
        target = None if self.change_target is None else self.change_target.to(device)
        if image is self.image and target is self.change_target:
            return self
        return TrainView(self.camera, image, target)


@dataclass
class FitResult:
    """What :func:`fit` returns: the model on the initial Gaussians' device, losses every 10 steps."""

    gaussians: Gaussians
    losses: list[float] = field(default_factory=list)
    n_gaussians: list[int] = field(default_factory=list)


def position_lr(step: int, config: TrainConfig, extent: float) -> float:
    """Exponential decay from ``position_lr_init`` to ``position_lr_final`` over ``position_lr_steps``.

    As in 3DGS the schedule spans 30 000 steps whatever the run length, and is scaled by the extent.
    """
    t = min(max(step / max(config.position_lr_steps, 1), 0.0), 1.0)
    log_lr = (1 - t) * math.log(config.position_lr_init) + t * math.log(config.position_lr_final)
    return math.exp(log_lr) * extent


def _learning_rates(config: TrainConfig, extent: float) -> dict[str, float]:
    return {
        "means": config.position_lr_init * extent,
        "log_scales": config.scaling_lr,
        "quats": config.rotation_lr,
        "opacity_logits": config.opacity_lr,
        "sh_dc": config.sh_lr,
        "sh_rest": config.sh_lr / 20.0,
        "change": config.change_lr,
        "change_opacity_logits": config.change_opacity_lr,
    }


class Optimiser:
    """Adam over the Gaussian tensors whose moments follow every clone, split and prune."""

    def __init__(self, gaussians: Gaussians, config: TrainConfig, extent: float):
        lrs = _learning_rates(config, extent)
        trainable = ["change", "change_opacity_logits"] if not config.train_colors else list(lrs)
        self.names = [n for n in gaussians.tensors() if n in trainable]
        if not self.names:
            raise ValueError("nothing to optimise: train_colors=False needs Gaussians with change channels")
        tensors = {k: v.detach().clone().requires_grad_(k in self.names) for k, v in gaussians.tensors().items()}
        self.gaussians = replace(gaussians, **tensors)
        groups = [{"params": [tensors[n]], "lr": lrs[n], "name": n} for n in self.names]
        # fused: one pass per tensor instead of ~10 elementwise ops (same update up to rounding)
        self.adam = torch.optim.Adam(groups, lr=0.0, eps=1e-15, fused=_FUSED_ADAM)

    def set_lr(self, name: str, lr: float) -> None:
        for group in self.adam.param_groups:
            if group["name"] == name:
                group["lr"] = lr

    def rebuild(self, keep: torch.Tensor, appended: Gaussians | None = None) -> None:
        """Keep the Gaussians indexed by ``keep`` and append ``appended`` (fresh Adam moments)."""
        new = {}
        for name, old in self.gaussians.tensors().items():
            value = old.detach()[keep]
            if appended is not None:
                value = torch.cat([value, appended.tensors()[name].detach()])
            new[name] = value.requires_grad_(name in self.names)
        for group in self.adam.param_groups:
            old = group["params"][0]
            param = new[group["name"]]
            state = self.adam.state.pop(old, None)
            if state:
                for key in ("exp_avg", "exp_avg_sq"):
                    moment = state[key][keep]
                    if appended is not None:
                        pad = torch.zeros((len(appended), *moment.shape[1:]), dtype=moment.dtype,
                                          device=moment.device)
                        moment = torch.cat([moment, pad])
                    state[key] = moment
                self.adam.state[param] = state
            group["params"] = [param]
        self.gaussians = replace(self.gaussians, **new)

    def reset(self, name: str, value: torch.Tensor) -> None:
        """Overwrite one tensor's values and zero its Adam moments (3DGS opacity reset)."""
        tensor = getattr(self.gaussians, name)
        with torch.no_grad():
            tensor.copy_(value)
        state = self.adam.state.get(tensor)
        if state:
            state["exp_avg"].zero_()
            state["exp_avg_sq"].zero_()


def _probe_fused_adam() -> bool:
    try:
        p = torch.zeros(2, requires_grad=True)
        opt = torch.optim.Adam([p], lr=0.1, fused=True)
        p.grad = torch.ones(2)
        opt.step()
        return True
    except (RuntimeError, TypeError, ValueError):  # an older torch or a device without the kernel
        return False


_FUSED_ADAM = _probe_fused_adam()


@contextmanager
def torch_threads(n: int | None):
    """Run with ``n`` torch intra-op threads (unchanged for None), restoring the count afterwards.

    A torch reduction large enough to be split over threads rounds differently on another thread
    count, so a loop of small torch ops that should give every machine the same result runs on a
    fixed count (training: :func:`_training_threads`; the relighting fit: ``splatkit.relight``).
    """
    before = torch.get_num_threads()
    if n is not None and n != before:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def _training_threads(backend: str, device: torch.device) -> int | None:
    """Torch threads while training: 1 when the numba kernels do the parallel work.

    The torch ops of a step are small (N-element vectors, one image): splitting them over two
    threads gains little, while every parallel op is a barrier that, on a loaded 2-core machine,
    waits for a descheduled thread -- a step ran 2.5x slower with two torch threads than with one
    next to two busy processes (numba keeps its own threads for the compositing). The
    environment variable ``SPLATKIT_TRAIN_TORCH_THREADS`` overrides (0: leave torch alone).
    """
    env = os.environ.get("SPLATKIT_TRAIN_TORCH_THREADS")
    if env is not None:
        return int(env) or None
    return 1 if resolve_backend(backend, device) == "numba" else None


def fit(
    gaussians: Gaussians,
    views: Sequence[TrainView],
    config: TrainConfig | None = None,
    *,
    extent: float | None = None,
    progress: bool | str = True,
    callback: Callable[[int, Gaussians, float], None] | None = None,
) -> FitResult:
    """Optimise Gaussians on training views.

    Parameters
    ----------
    gaussians : Gaussians
        Initial model (not modified).
    views : sequence of TrainView
        Training images and, optionally, change targets.
    config : TrainConfig
        Its ``device`` decides where the training runs (:func:`resolve_device`).
    extent : float, optional
        Scene extent; by default 1.1 x the largest camera distance from the camera centroid.
    progress : bool or str
        Show a tqdm bar (a string is used as its label).
    callback : callable, optional
        ``callback(step, gaussians, loss)`` after every step.

    Returns
    -------
    FitResult
        The optimised Gaussians (detached, on the device of ``gaussians``) and the loss / size
        history (every 10 steps). ``callback`` sees the Gaussians on the training device.

    Raises
    ------
    ConfigError
        ``config.device`` or ``config.backend`` cannot be used here (no CUDA, gsplat missing, numba on CUDA).
    """
    config = config or TrainConfig()
    if not views:
        raise ValueError("fit: no training views")
    if len(gaussians) == 0:
        raise ValueError("fit: no Gaussians to optimise (empty initial point cloud)")
    device = resolve_device(config.device)
    if resolve_backend(config.backend, device) == "gsplat":
        from splatkit.raster.gsplat_backend import load_gsplat

        load_gsplat()  # fail before the first step, not in it
    gaussians.check_finite()  # once: the steps skip the rasterizer's per-call check
    home = gaussians.device
    with torch_threads(_training_threads(config.backend, device)):
        result = _fit(gaussians.to(device), [v.to(device) for v in views], config, extent=extent,
                      progress=progress, callback=callback)
    result.gaussians = result.gaussians.to(home)
    return result


def _fit(gaussians, views, config, *, extent, progress, callback) -> FitResult:
    extent = extent if extent is not None else camera_extent([v.camera for v in views])
    device = gaussians.device
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    opt = Optimiser(gaussians, config, extent)
    stats = DensifyStats(len(gaussians), device)
    background = torch.tensor(config.background, dtype=torch.float32, device=device)
    densify = config.densify and config.train_colors
    sh_degree = min(config.sh_degree_start, config.max_sh_degree) if config.train_colors else config.max_sh_degree
    result = FitResult(gaussians)
    # Has max_gaussians limited densification yet? A model that starts at its budget (the change stage
    # continuing a capped 3DGS_ref) is bound from the start: it could not regrow what the oversized
    # pruning would remove in its first round.
    budget_bound = config.max_gaussians is not None and len(gaussians) >= config.max_gaussians
    order: list[int] = []
    # Only the change channels train (no densification): each view's projection and bins are fixed.
    frozen_geometry = not config.train_colors and resolve_backend(config.backend, device) != "gsplat"
    geometries = ViewGeometries(config.backend) if frozen_geometry else None
    label = progress if isinstance(progress, str) else "fit"
    last_step = config.start_step + config.iterations
    bar = tqdm(range(config.start_step + 1, last_step + 1), desc=label, disable=not progress, dynamic_ncols=True,
               leave=False)
    for step in bar:
        if "means" in opt.names:
            opt.set_lr("means", position_lr(step, config, extent))
        if config.train_colors and step % config.sh_degree_every == 0:
            sh_degree = min(sh_degree + 1, config.max_sh_degree)
        if not order:
            order = list(rng.permutation(len(views)))
        index = order.pop()
        view = views[index]
        g = opt.gaussians
        use_change = g.has_change and view.change_target is not None
        use_rgb = config.train_colors and view.image is not None
        if not (use_rgb or use_change):
            continue
        out = rasterize(
            g, view.camera, background=background, sh_degree=sh_degree,
            extra={"change": change_stream(g, view.camera)} if use_change else None, backend=config.backend,
            check_finite=False, rgb=use_rgb, depth=False,
            geometry=None if geometries is None else geometries.get(index, g, view.camera),
        )
        loss = _view_loss(out, view, config.lambda_dssim, device)
        if not loss.requires_grad:
            continue
        if not bool(torch.isfinite(loss)):
            opt.gaussians.check_finite()  # names the parameter that went non-finite, if one did
        loss.backward()
        means2d_grad = None if out.means2d is None else out.means2d.grad
        if densify and step < config.densify_until and means2d_grad is not None and out.radii is not None:
            stats.add(means2d_grad, out.radii, view.camera.width, view.camera.height)
        opt.adam.step()
        opt.adam.zero_grad(set_to_none=True)

        if densify and step < config.densify_until:
            if step > config.densify_from and step % config.densify_every == 0:
                budget_bound |= densify_and_prune(opt, stats, config, extent, step, generator,
                                                  prune_oversized=not budget_bound)
                stats = DensifyStats(len(opt.gaussians), device)
            # 3DGS saves the final model before its reset would apply, so a reset on the last step is void.
            if step % config.opacity_reset_every == 0 and step < last_step:
                reset_opacities(opt)
        loss_value = float(loss.detach())
        if step % 10 == 0 or step == last_step:
            result.losses.append(loss_value)
            result.n_gaussians.append(len(opt.gaussians))
            bar.set_postfix(loss=f"{loss_value:.4f}", n=len(opt.gaussians))
        if callback is not None:
            callback(step, opt.gaussians, loss_value)
    bar.close()
    result.gaussians = opt.gaussians.detach()
    return result


def _view_loss(out, view: TrainView, lambda_dssim: float, device: torch.device) -> torch.Tensor:
    """Photometric loss of the colour render and of the change stream, each where it was rendered."""
    loss = torch.zeros((), device=device)
    if out.rgb is not None and view.image is not None:
        loss = loss + photometric_loss(out.rgb, view.image, lambda_dssim)
    if "change" in out.extra and view.change_target is not None:
        loss = loss + photometric_loss(out.extra["change"], view.change_target[None], lambda_dssim)
    return loss


@torch.no_grad()
def evaluate(gaussians: Gaussians, views: Sequence[TrainView], *, background=(0.0, 0.0, 0.0), backend="auto"):
    """Mean PSNR (dB) and SSIM of renders against the views' images."""
    from splatkit.losses import ssim

    if not views:
        return {"psnr": float("nan"), "ssim": float("nan"), "n_views": 0}
    bg = torch.tensor(background, dtype=torch.float32, device=gaussians.device)
    psnrs, ssims = [], []
    for view in views:
        rendered = rasterize(gaussians, view.camera, background=bg, backend=backend, depth=False).rgb
        if rendered is None or view.image is None:
            raise ValueError(f"evaluate: view {view.camera.name!r} has no image to compare with")
        rgb = rendered.clamp(0, 1)
        image = view.image.to(rgb.device)
        psnrs.append(psnr(rgb, image))
        ssims.append(float(ssim(rgb, image)))
    return {"psnr": float(np.mean(psnrs)), "ssim": float(np.mean(ssims)), "n_views": len(views)}
