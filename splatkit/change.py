"""The MV-3DCD change pipeline: five stages, each a function, each cached under the run folder.

1. :func:`fit_reference` — 3DGS_ref on the reference views.
2. :func:`inference_candidates` — render 3DGS_ref at the inference poses, candidate masks per view.
3. :func:`fit_change` — Change-3DGS_inf: 3DGS_ref plus change channels (c̃, α̃) and seed Gaussians
   where the candidate masks put added structure (:mod:`splatkit.change_seeds`), optimised on the
   inference images (RGB) and the candidate masks (change stream) jointly, densification on.
4. :func:`augment` — render Change-3DGS_inf at the reference poses, candidate masks against the
   reference images, fine-tune only the change channels on both mask sets.
5. :func:`render_masks` — change map, alpha (3DGS_ref's) and binary mask for any camera.

:class:`Pipeline` composes them with caching: a stage is skipped on re-run when a JSON stamp next
to its output records the same inputs (configuration, upstream stage, instance fingerprint), so
an interrupted run resumes from the last finished stage.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from splatkit.cameras import Camera, camera_extent
from splatkit.datasets.paslcd import Instance, View
from splatkit.gaussians import Gaussians
from splatkit.io import write_json_atomic
from splatkit.masks import THRESHOLD, CandidateMasks, candidate_masks, load_external_masks
from splatkit.raster import change_stream, rasterize
from splatkit.train import TrainConfig, TrainView, fit

MASK_KINDS = ("f", "s", "fs")
INIT_POINTS = ("auto", "sparse", "interpolated")
CHANGE_TARGETS = ("binary", "continuous")
#: How the change stage schedules its steps, see ``DetectConfig.change_schedule``.
CHANGE_SCHEDULES = ("continue", "restart")
#: Densification budget of ``max_gaussians="auto"``, per pixel of one reference image.
AUTO_GAUSSIANS_PER_PIXEL = 1.0
#: Steps that train the change channels in the paper: 3000 joint + 3000 augmented.
PAPER_CHANGE_STEPS = 6000


@dataclass
class DetectConfig:
    """Settings of a change-detection run (defaults: the paper's).

    Attributes
    ----------
    ref_iterations, change_iterations, aug_iterations : int
        Steps of stages 1, 3 and 4 (paper: 7000, 3000, 3000).
    masks : str
        Candidate masks supervising the change stream: ``"fs"`` (M_F·M_S), ``"f"``, ``"s"`` or
        ``"external:DIR"`` (per-view masks of another method, matched by file stem).
    features : str
        Feature extractor for M_F (``efficientnet_lite0`` offline default, ``dinov2_vitl14`` paper).
    weights : str, optional
        Local weights folder for the extractor.
    augment : bool
        Stage 4 on/off (``--no-aug``).
    alpha_filter : bool
        Multiply the rendered change by ``1(alpha >= 0.5)`` (``--no-alpha`` turns it off).
    change_sh_degree : int
        SH degree of c̃ (paper: 0; the ablation uses 0..3).
    change_value_init : float
        Initial c̃. 0.5 is the zero SH coefficient (the natural SH initialisation) and the decision
        boundary: with c̃'s small learning rate (SH dc lr / 20) a change value starting at 0 could
        not reach 0.5 within the paper's 6000 change steps, while from 0.5 the sign of the first
        Adam steps already decides the mask and α̃ (lr 0.05) learns where change is visible.
    change_opacity_init : float
        Initial α̃ (0.1).
    change_target : str
        What the change stream is fitted to: ``"binary"`` (default), ``1(M >= 0.5)`` of the
        supervising masks, or ``"continuous"``, the masks themselves (M_FS is 0 or in [0.5, 1]).
        With continuous targets the L1 term pulls a changed pixel's rendered change down to its
        mask value (median 0.63-0.73 on the synthetic suite), so the multi-view consensus lands at
        the 0.5 cut and thin or partly marked changes are lost. The authors' code behaves like the binary
        target: it reads the saved masks back as 0..255 values, which the change stream never
        reaches, so its L1 term only ever pushes a marked pixel up. Binary targets keep that
        behaviour with the SSIM term still on the [0, 1] scale.
    change_schedule : str
        ``"continue"``: the change stage takes the steps after 3DGS_ref's (ref_iterations + 1 ..
        ref_iterations + change_iterations) of the same 3DGS schedule, as the authors' code resumes
        the reference checkpoint: the position learning rate goes on decaying, densification runs
        every 100 steps from the first, and an opacity reset falls where the schedule puts one (at
        7000 + 3000 steps, at step 9000). ``"restart"``: a fresh schedule from step 1 (position
        learning rate back at its initial value, densification only after 500 steps).
    hull_seeds : bool
        Add Gaussians where the inference capture shows structure 3DGS_ref lacks before the change
        stage (default; :mod:`splatkit.change_seeds`: the reference's free space that the candidate
        masks mark in most views). Without them an added object has to grow out of the surface
        behind it (``--no-hull-seeds``: 6.3% lower mIoU on the synthetic suite).
    change_lr : float, optional
        Learning rate of c̃. ``None``: the paper's (SH dc lr / 20 = 1.25e-4) scaled by
        ``max(1, 6000 / (change_iterations + aug_iterations))``. Adam moves a parameter by about
        its learning rate per step, so this keeps the reach of c̃ at the paper's 6000 change steps
        when a run uses fewer; at the paper's iteration counts it is exactly the paper's value.
    init_points : str
        Initial points of 3DGS_ref: ``"interpolated"`` (default: the model's points plus points on
        the surfaces between them, :mod:`splatkit.init_points`; SfM points cover only the matchable
        textures, and a short schedule never grows Gaussians onto the bare surfaces between them),
        ``"sparse"`` (the model's points only, as 3DGS and the paper) or ``"auto"``: interpolated
        for an instance that ``splatkit register`` wrote (it has a ``registration.json``), sparse
        otherwise. On the synthetic suite with true poses, interpolated is +2.0% mIoU over sparse
        (15 of 20 instances better).
    max_gaussians : int, "auto" or None
        Densification stops growing beyond this count. ``"auto"`` (default): one Gaussian per pixel
        of a reference image (32 400 at 240x135), see :data:`AUTO_GAUSSIANS_PER_PIXEL`; ``None``:
        unlimited, as 3DGS (at 240x135 the paper's schedule then grows to ~200k Gaussians, which
        makes each step ~3x slower for no gain a 240x135 mask can show).
    """

    ref_iterations: int = 7000
    change_iterations: int = 3000
    aug_iterations: int = 3000
    masks: str = "fs"
    features: str = "efficientnet_lite0"
    weights: str | None = None
    augment: bool = True
    alpha_filter: bool = True
    change_sh_degree: int = 0
    change_value_init: float = 0.5
    change_opacity_init: float = 0.1
    change_target: str = "binary"
    change_schedule: str = "restart"
    hull_seeds: bool = True
    change_lr: float | None = None
    sh_degree: int = 3
    init_points: str = "interpolated"
    max_gaussians: int | str | None = "auto"
    seed: int = 0
    backend: str = "auto"

    def __post_init__(self) -> None:
        if self.masks not in MASK_KINDS and not self.masks.startswith("external:"):
            raise ValueError(f"masks must be one of {MASK_KINDS} or external:DIR, got {self.masks!r}")
        if self.init_points not in INIT_POINTS:
            raise ValueError(f"init_points must be one of {INIT_POINTS}, got {self.init_points!r}")
        if self.change_target not in CHANGE_TARGETS:
            raise ValueError(f"change_target must be one of {CHANGE_TARGETS}, got {self.change_target!r}")
        if self.change_schedule not in CHANGE_SCHEDULES:
            raise ValueError(f"change_schedule must be one of {CHANGE_SCHEDULES}, got {self.change_schedule!r}")
        if not 0 <= self.change_sh_degree <= 3:
            raise ValueError(f"change SH degree must be in 0..3, got {self.change_sh_degree}")
        if not (self.max_gaussians in ("auto", None) or (isinstance(self.max_gaussians, int)
                                                            and self.max_gaussians > 0)):
            raise ValueError(f"max_gaussians must be a positive int, 'auto' or None, got {self.max_gaussians!r}")

    def resolved(self, instance: Instance) -> DetectConfig:
        """This configuration with the ``"auto"`` settings decided for ``instance``.

        ``max_gaussians``: the instance's budget; ``init_points``: interpolated for a registered one.
        """
        out = self
        if self.init_points == "auto":
            registered = (Path(instance.root) / "registration.json").is_file()
            out = replace(out, init_points="interpolated" if registered else "sparse")
        if self.max_gaussians == "auto":
            views = instance.reference or instance.inference
            pixels = views[0].camera.width * views[0].camera.height if views else 0
            out = replace(out, max_gaussians=max(1, round(AUTO_GAUSSIANS_PER_PIXEL * pixels)))
        return out

    @property
    def effective_change_lr(self) -> float:
        """The c̃ learning rate used (see ``change_lr``)."""
        if self.change_lr is not None:
            return self.change_lr
        steps = self.change_iterations + (self.aug_iterations if self.augment else 0)
        return TrainConfig().change_lr * max(1.0, PAPER_CHANGE_STEPS / max(steps, 1))

    def train_config(self, stage: str) -> TrainConfig:
        """The optimiser settings of stage ``"reference"``, ``"change"`` or ``"augment"``.

        ``max_gaussians`` must be resolved first (:meth:`resolved`).
        """
        if self.max_gaussians == "auto":
            raise ValueError("DetectConfig.train_config: resolve max_gaussians='auto' with .resolved(instance) first")
        base = TrainConfig(max_sh_degree=self.sh_degree, max_gaussians=self.max_gaussians, seed=self.seed,
                           backend=self.backend, change_lr=self.effective_change_lr)
        if stage == "reference":
            return replace(base, iterations=self.ref_iterations)
        if stage == "change":
            # Continues from a converged 3DGS_ref: full SH degree from the start.
            start = self.ref_iterations if self.change_schedule == "continue" else 0
            return replace(base, iterations=self.change_iterations, sh_degree_start=self.sh_degree, start_step=start)
        if stage == "augment":
            return replace(base, iterations=self.aug_iterations, train_colors=False, densify=False)
        raise ValueError(f"unknown stage {stage!r}")


@dataclass
class ChangeMaps:
    """Rendered change masks for a list of cameras, each (B, H, W) float32.

    Attributes
    ----------
    change : continuous change map (the change stream).
    alpha : accumulated RGB opacity used by the filter (3DGS_ref's when given, see :func:`render_masks`).
    binary : ``1(change >= 0.5) · 1(alpha >= 0.5)`` (or without the alpha term).
    names : camera names.
    """

    change: np.ndarray
    alpha: np.ndarray
    binary: np.ndarray
    names: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------- stages
def train_views(views: list[View], targets: np.ndarray | None = None, with_images: bool = True) -> list[TrainView]:
    """Training views of loaded views: images (3, H, W) and, optionally, (B, H, W) change targets."""
    out = []
    for i, view in enumerate(views):
        image = torch.from_numpy(view.image()).permute(2, 0, 1).contiguous() if with_images else None
        target = None if targets is None else torch.from_numpy(np.ascontiguousarray(targets[i], dtype=np.float32))
        out.append(TrainView(view.camera, image, target))
    return out


def fit_reference(instance: Instance, config: DetectConfig, *, progress=True) -> Gaussians:
    """Stage 1: 3DGS_ref from the instance's point cloud, trained on the reference views."""
    if not instance.reference:
        raise ValueError(f"{instance.root}: no reference images (file names without 'test')")
    if len(instance.points) == 0:
        raise ValueError(f"{instance.root}: the COLMAP model has no 3D points to initialise the Gaussians")
    config = config.resolved(instance)
    views = train_views(instance.reference)
    points, colors = instance.points, instance.colors
    if config.init_points == "interpolated":
        from splatkit.init_points import interpolated_points

        images = [v.image.permute(1, 2, 0).numpy() for v in views]
        extra, extra_colors = interpolated_points(points, [v.camera for v in views], images, seed=config.seed)
        points, colors = np.vstack([points, extra]), np.vstack([colors, extra_colors])
    init = Gaussians.from_points(points, colors, sh_degree=config.sh_degree)
    cfg = config.train_config("reference")
    return fit(init, views, cfg, extent=reference_extent(instance),
               progress="1/4 reference 3DGS" if progress else False).gaussians


def reference_extent(instance: Instance) -> float:
    """Scene extent of the reference capture (also used for the change model: one frame)."""
    return camera_extent([v.camera for v in instance.reference])


@torch.no_grad()
def render_views(g: Gaussians, cameras: list[Camera], *, backend="auto", change=False):
    """RGB (B, H, W, 3), alpha (B, H, W) and, with ``change``, change (B, H, W) renders."""
    rgbs, alphas, changes = [], [], []
    for cam in cameras:
        out = rasterize(g, cam, extra={"change": change_stream(g, cam)} if change else None, backend=backend)
        rgbs.append(out.rgb.clamp(0, 1).permute(1, 2, 0).numpy())
        alphas.append(out.alpha.numpy())
        if change:
            changes.append(out.extra["change"][0].clamp(0, 1).numpy())
    return np.stack(rgbs), np.stack(alphas), (np.stack(changes) if change else None)


def _stack_images(views: list[View]) -> np.ndarray:
    return np.stack([v.image() for v in views])


def compare(rendered: np.ndarray, real: np.ndarray, config: DetectConfig, extractor=None) -> CandidateMasks:
    """Candidate masks of pose-aligned (rendered, real) image pairs, (B, H, W, 3) each."""
    from splatkit.features import get_extractor

    extractor = extractor or get_extractor(config.features, weights=config.weights)
    return candidate_masks(rendered, real, extractor, seed=config.seed)


def inference_candidates(g_ref: Gaussians, instance: Instance, config: DetectConfig, extractor=None):
    """Stage 2: 3DGS_ref rendered at the inference poses and the candidate masks of each view.

    Returns
    -------
    rendered : (B, H, W, 3) float32
    alpha : (B, H, W) float32
    masks : CandidateMasks
    """
    _check_same_size(instance.inference)
    rendered, alpha, _ = render_views(g_ref, [v.camera for v in instance.inference], backend=config.backend)
    return rendered, alpha, compare(rendered, _stack_images(instance.inference), config, extractor)


def change_targets(masks: np.ndarray, config: DetectConfig) -> np.ndarray:
    """(B, H, W) float32 targets of the change stream from (B, H, W) masks (``config.change_target``)."""
    if config.change_target == "binary":
        return (masks >= THRESHOLD).astype(np.float32)
    return np.asarray(masks, dtype=np.float32)


def supervision(masks: CandidateMasks, config: DetectConfig, views: list[View]) -> np.ndarray:
    """(B, H, W) change targets: the selected candidate masks, or external masks by stem."""
    if config.masks.startswith("external:"):
        h, w = masks.combined.shape[1:]
        external = load_external_masks(config.masks.split(":", 1)[1], [Path(v.name).stem for v in views], (h, w))
        return change_targets(external, config)
    return change_targets(masks.select(config.masks), config)


def fit_change(g_ref: Gaussians, instance: Instance, targets: np.ndarray, config: DetectConfig, *, progress=True):
    """Stage 3: Change-3DGS_inf from 3DGS_ref, RGB on the inference images + change on ``targets``."""
    init = g_ref.with_change(config.change_sh_degree, value=config.change_value_init,
                             opacity=config.change_opacity_init)
    if config.hull_seeds:
        init = _with_hull_seeds(init, instance, targets, config)
    return fit(init, train_views(instance.inference, targets), config.resolved(instance).train_config("change"),
               extent=reference_extent(instance), progress="2/4 change 3DGS" if progress else False).gaussians


@torch.no_grad()
def _with_hull_seeds(init: Gaussians, instance: Instance, targets: np.ndarray, config: DetectConfig) -> Gaussians:
    """``init`` plus Gaussians at the free-space hull of the marked silhouettes (``config.hull_seeds``)."""
    from splatkit.change_seeds import added_structure_seeds

    cameras = [v.camera for v in instance.inference]
    renders = [rasterize(init, cam, backend=config.backend) for cam in cameras]
    depths = np.stack([r.depth.numpy() for r in renders])
    alphas = np.stack([r.alpha.numpy() for r in renders])
    if not (alphas >= 0.5).any():
        warnings.warn(f"{instance.name}: 3DGS_ref renders nothing opaque at the inference poses (are they registered "
                      "in the reference's frame?); no hull seeds", stacklevel=3)
        return init
    means = init.means.numpy()
    bounds = np.stack([np.percentile(means, 0.5, axis=0), np.percentile(means, 99.5, axis=0)])
    points, colors = added_structure_seeds(cameras, _stack_images(instance.inference), targets, depths, alphas,
                                           bounds)
    if len(points) == 0:
        return init
    seeds = Gaussians.from_points(points, colors, sh_degree=init.sh_degree).with_change(
        config.change_sh_degree, value=config.change_value_init, opacity=config.change_opacity_init)
    return Gaussians.concat([init, seeds])


def augment(
    g_change: Gaussians, instance: Instance, inf_targets: np.ndarray, config: DetectConfig, *, extractor=None,
    progress=True,
):
    """Stage 4: masks at the reference poses (Change-3DGS_inf vs I_ref), change-only fine-tune on both sets.

    Returns
    -------
    g_aug : Gaussians
    ref_masks : CandidateMasks
        The candidate masks of the reference views (what augmentation added).
    """
    rendered, _, _ = render_views(g_change, [v.camera for v in instance.reference], backend=config.backend)
    ref_masks = compare(rendered, _stack_images(instance.reference), config, extractor)
    ref_targets = change_targets(ref_masks.select(config.masks if config.masks in MASK_KINDS else "fs"), config)
    views = train_views(instance.inference, inf_targets, with_images=False)
    views += train_views(instance.reference, ref_targets, with_images=False)
    g_aug = fit(g_change, views, config.resolved(instance).train_config("augment"), extent=reference_extent(instance),
                progress="3/4 augmented change" if progress else False).gaussians
    return g_aug, ref_masks


def render_masks(g: Gaussians, cameras: list[Camera], *, alpha_filter: bool = True, reference: Gaussians | None = None,
                 backend="auto") -> ChangeMaps:
    """Stage 5: the multi-view change masks of any cameras (inference, held-out or a camera path).

    Parameters
    ----------
    g : Gaussians
        The change-aware model (Change-3DGS).
    cameras : list of Camera
    alpha_filter : bool
        Keep change only where the alpha is >= 0.5 (the paper's ``M = M_ren · 1(A_ren >= 0.5)``).
    reference : Gaussians, optional
        3DGS_ref. Its alpha is the paper's ``A_ren``, rendered alongside the reference image: it is
        low where the reference capture saw nothing, which is what the filter removes. Without it
        the change model's own alpha is used; that one is also low where an object was removed and
        the surface behind it was not reconstructed, and the filter then cuts true changes.

    Returns
    -------
    ChangeMaps
        ``alpha`` is the alpha the filter used.
    """
    if not g.has_change:
        raise ValueError("render_masks needs a change-aware model (Gaussians with change channels)")
    if not cameras:
        return ChangeMaps(np.zeros((0, 1, 1), np.float32), np.zeros((0, 1, 1), np.float32),
                          np.zeros((0, 1, 1), np.float32))
    _, alpha, change = render_views(g, cameras, backend=backend, change=True)
    if reference is not None:
        _, alpha, _ = render_views(reference, cameras, backend=backend)
    binary = change >= 0.5
    if alpha_filter:
        binary &= alpha >= 0.5
    return ChangeMaps(change.astype(np.float32), alpha.astype(np.float32), binary.astype(np.float32),
                      [c.name for c in cameras])


def _check_same_size(views: list[View]) -> None:
    sizes = {v.camera.size for v in views}
    if len(sizes) > 1:
        raise ValueError(f"inference cameras have different sizes {sorted(sizes)}; candidate masks are batched "
                         "per size: resize the images to one size or load with a downscale that equalises them")


# ---------------------------------------------------------------------------------------------- caching
def views_fingerprint(views: list[View], points: np.ndarray | None = None) -> str:
    """Hash of what a stage reads from views: names, file sizes and times, cameras (and points)."""
    h = hashlib.sha256()
    for view in views:
        st = os.stat(view.image_path)
        cam = view.camera
        h.update(f"{view.name}|{st.st_size}|{st.st_mtime_ns}|{cam.fx:.6g},{cam.fy:.6g},{cam.cx:.6g},"
                 f"{cam.cy:.6g},{cam.width}x{cam.height}|".encode())
        h.update(np.round(np.r_[cam.R.ravel(), cam.t], 9).tobytes())
    if points is not None:
        h.update(np.ascontiguousarray(points, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def instance_fingerprint(instance: Instance) -> str:
    """Hash of everything the pipeline reads from an instance."""
    return views_fingerprint(instance.reference + instance.inference, instance.points)


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


class _StageCache:
    """Stage outputs under ``run/cache`` with a stamp file recording the key they were made with."""

    def __init__(self, run_dir: Path):
        self.dir = run_dir / "cache"
        self.dir.mkdir(parents=True, exist_ok=True)

    def _stamp(self, stage: str) -> Path:
        return self.dir / f"{stage}.json"

    def hit(self, stage: str, key: str, *files: Path) -> bool:
        stamp = self._stamp(stage)
        if not stamp.is_file() or not all(f.is_file() for f in files):
            return False
        return json.loads(stamp.read_text()).get("key") == key

    def done(self, stage: str, key: str, seconds: float) -> None:
        write_json_atomic(self._stamp(stage), {"key": key, "seconds": round(seconds, 2)})

    def seconds(self, stage: str) -> float | None:
        stamp = self._stamp(stage)
        return json.loads(stamp.read_text()).get("seconds") if stamp.is_file() else None


def _save_array(path: Path, array: np.ndarray) -> None:
    """``np.save`` through a temporary file: a stage file is replaced, never written into (seeded caches
    share files by hard link, and an interrupted run must not leave half a file)."""
    tmp = path.with_name(path.stem + ".tmp.npy")
    np.save(tmp, array)
    os.replace(tmp, path)


def _save_masks(path: Path, masks: CandidateMasks) -> None:
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(tmp, **{k: getattr(masks, k) for k in ("feature_diff", "feature", "structure", "combined")})
    os.replace(tmp, path)


def _load_masks(path: Path) -> CandidateMasks:
    with np.load(path) as data:
        return CandidateMasks(**{k: data[k] for k in data.files})


@dataclass
class PipelineResult:
    """Everything a run produced (arrays are (B, H, W) float32 over the inference views)."""

    g_ref: Gaussians
    g_change: Gaussians
    g_final: Gaussians
    rendered: np.ndarray
    inf_masks: CandidateMasks
    ref_masks: CandidateMasks | None
    maps: ChangeMaps
    stage_seconds: dict[str, float]


class Pipeline:
    """Runs the stages for one instance into ``run_dir``, reusing every stage whose inputs are unchanged."""

    def __init__(self, instance: Instance, run_dir: str | os.PathLike, config: DetectConfig | None = None,
                 *, progress: bool = True):
        self.instance = instance
        self.run_dir = Path(run_dir)
        self.config = config or DetectConfig()
        self.progress = progress
        self.cache = _StageCache(self.run_dir)
        self._extractor = None

    @property
    def extractor(self):
        from splatkit.features import get_extractor

        if self._extractor is None:
            self._extractor = get_extractor(self.config.features, weights=self.config.weights)
        return self._extractor

    def _timed(self, stage, key, files, compute, load, seconds):
        if self.cache.hit(stage, key, *files):
            tqdm.write(f"[{stage}] cached ({self.cache.seconds(stage)} s when computed)") if self.progress else None
            seconds[stage] = 0.0
            return load()
        start = time.perf_counter()
        value = compute()
        seconds[stage] = time.perf_counter() - start
        self.cache.done(stage, key, seconds[stage])
        return value

    def run(self) -> PipelineResult:
        cfg, inst, c = self.config.resolved(self.instance), self.instance, self.cache.dir
        if not inst.inference:
            raise ValueError(f"{inst.root}: no inference images (file names containing 'test')")
        seconds: dict[str, float] = {}
        # 3DGS_ref depends on the reference capture only: experiments that vary the inference set reuse it.
        ref_fingerprint = views_fingerprint(inst.reference, inst.points)
        inf_fingerprint = views_fingerprint(inst.inference)
        geometry = {k: v for k, v in asdict(cfg).items() if k not in ("masks", "augment", "alpha_filter")}

        def save_model(g, path):
            g.save_ply(path)
            return g

        # The sparse init stays out of the key so runs made before the option still hit their cache.
        init = () if cfg.init_points == "sparse" else (cfg.init_points,)
        ref_key = _key("reference", ref_fingerprint, cfg.ref_iterations, cfg.sh_degree, cfg.max_gaussians, cfg.seed,
                       *init)
        g_ref = self._timed("reference", ref_key, [c / "reference.ply"],
                            lambda: save_model(fit_reference(inst, cfg, progress=self.progress), c / "reference.ply"),
                            lambda: Gaussians.load_ply(c / "reference.ply"), seconds)

        cand_key = _key("candidates", ref_key, inf_fingerprint, cfg.features, cfg.weights, cfg.seed)

        def candidates():
            rendered, _, masks = inference_candidates(g_ref, inst, cfg, self.extractor)
            _save_array(c / "rendered_inference.npy", rendered)
            _save_masks(c / "inference_masks.npz", masks)
            return rendered, masks

        rendered, inf_masks = self._timed(
            "candidates", cand_key, [c / "rendered_inference.npy", c / "inference_masks.npz"], candidates,
            lambda: (np.load(c / "rendered_inference.npy"), _load_masks(c / "inference_masks.npz")), seconds)
        targets = supervision(inf_masks, cfg, inst.inference)
        if not (targets >= 0.5).any():
            warnings.warn(f"{inst.name}: the candidate masks are empty in every inference view; the change model "
                          "will predict no change", stacklevel=2)

        change_key = _key("change", cand_key, cfg.masks, cfg.change_iterations, cfg.change_sh_degree,
                          cfg.change_value_init, cfg.change_opacity_init, cfg.effective_change_lr,
                          _targets_digest(targets), geometry)
        g_change = self._timed(
            "change", change_key, [c / "change.ply"],
            lambda: save_model(fit_change(g_ref, inst, targets, cfg, progress=self.progress), c / "change.ply"),
            lambda: Gaussians.load_ply(c / "change.ply"), seconds)

        g_final, ref_masks = g_change, None
        if cfg.augment and cfg.aug_iterations > 0:
            aug_key = _key("augment", change_key, cfg.aug_iterations)  # change_key holds change_target

            def augmented():
                g, masks = augment(g_change, inst, targets, cfg, extractor=self.extractor, progress=self.progress)
                _save_masks(c / "reference_masks.npz", masks)
                return save_model(g, c / "augmented.ply"), masks

            g_final, ref_masks = self._timed(
                "augment", aug_key, [c / "augmented.ply", c / "reference_masks.npz"], augmented,
                lambda: (Gaussians.load_ply(c / "augmented.ply"), _load_masks(c / "reference_masks.npz")), seconds)

        start = time.perf_counter()
        maps = render_masks(g_final, [v.camera for v in inst.inference], alpha_filter=cfg.alpha_filter,
                            reference=g_ref, backend=cfg.backend)
        seconds["render"] = time.perf_counter() - start
        return PipelineResult(g_ref, g_change, g_final, rendered, inf_masks, ref_masks, maps, seconds)


def _targets_digest(targets: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(targets, dtype=np.float32).tobytes()).hexdigest()[:16]


__all__ = [
    "DetectConfig", "ChangeMaps", "Pipeline", "PipelineResult", "fit_reference", "inference_candidates",
    "fit_change", "augment", "render_masks", "render_views", "compare", "supervision", "change_targets",
    "instance_fingerprint", "views_fingerprint", "train_views",
]
