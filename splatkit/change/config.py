"""``DetectConfig``: every setting of a change-detection run, validated when it is made.

The fields map one to one onto ``splatkit detect`` flags (``ref_iterations`` <-> ``--ref-iterations``,
with the short ablation aliases ``--ref-iters``, ``--masks``, ``--no-aug`` ...) and onto the keys of a
``--config FILE.toml``. Registration of raw photo folders has its own table,
:class:`RegistrationConfig` (``[registration]`` in TOML).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, get_args

from splatkit.errors import ConfigError

MaskKind = str  # "fs" | "f" | "s" | "external:DIR"
InitPoints = Literal["interpolated", "sparse", "auto"]
ChangeTarget = Literal["binary", "continuous"]
ChangeSchedule = Literal["restart", "continue"]
Backend = Literal["auto", "torch", "numba", "gsplat"]
Device = Literal["cpu", "cuda", "auto"]
Matcher = Literal["exhaustive", "sequential", "vocabtree"]
Mapper = Literal["incremental", "global", "auto"]
CameraSharing = Literal["auto", "single", "per_image"]
Relight = Literal["none", "affine", "gain", "sh"]

MASK_KINDS = ("f", "s", "fs")
INIT_POINTS: tuple[str, ...] = get_args(InitPoints)
CHANGE_TARGETS: tuple[str, ...] = get_args(ChangeTarget)
CHANGE_SCHEDULES: tuple[str, ...] = get_args(ChangeSchedule)
BACKENDS: tuple[str, ...] = get_args(Backend)
DEVICES: tuple[str, ...] = get_args(Device)
CAMERA_SHARING: tuple[str, ...] = get_args(CameraSharing)
RELIGHT_MODES: tuple[str, ...] = get_args(Relight)
#: Densification budget of ``max_gaussians="auto"``, per pixel of one reference image.
AUTO_GAUSSIANS_PER_PIXEL = 1.0
#: Steps that train the change channels in the paper: 3000 joint + 3000 augmented.
PAPER_CHANGE_STEPS = 6000
#: ``downscale="auto"``: the smallest integer factor that brings the image width to at most this.
AUTO_DOWNSCALE_WIDTH = 320


def _choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(f"{name} must be one of {', '.join(map(str, allowed))}; got {value!r}")


def _count(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{name} must be an integer >= {minimum}; got {value!r}")


def _fraction(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < value < 1.0:
        raise ConfigError(f"{name} must be a number strictly between 0 and 1; got {value!r}")


@dataclass(frozen=True)
class RegistrationConfig:
    """How two raw photo folders are registered into one frame (pycolmap SfM, :func:`splatkit.sfm.register`).

    Attributes
    ----------
    matcher : {"exhaustive", "sequential", "vocabtree"}
        Image pairs to match (sequential for videos, vocabtree with ``vocab_tree`` for 300+ images).
    mapper : {"incremental", "global", "auto"}
        Reference reconstruction: COLMAP's incremental mapper, its global one (GLOMAP), or both keeping
        the model with more registered images.
    camera_model : str
        COLMAP camera model estimated before undistortion (``SIMPLE_RADIAL``, ``OPENCV``, ``PINHOLE`` ...).
    camera_sharing : {"auto", "single", "per_image"}
        Which photos share one camera model. ``"auto"``: the photos of one set taken with one camera
        (the same EXIF make, model and focal length, or no EXIF) and of one size share a camera, so
        undistortion gives them one size; ``"single"``: one camera per set (one size needed);
        ``"per_image"``: a camera for every photo (each undistorts to its own size, which the change
        pipeline rejects unless the sizes agree).
    max_features : int
        SIFT features per image.
    vocab_tree : str, optional
        COLMAP vocabulary-tree file for ``matcher="vocabtree"``.
    keep_size : bool
        Undistorted images keep the input size (else COLMAP crops to valid pixels).
    threads : int
        CPU threads of SfM (-1: all).
    """

    matcher: Matcher = "exhaustive"
    mapper: Mapper = "incremental"
    camera_model: str = "SIMPLE_RADIAL"
    camera_sharing: CameraSharing = "auto"
    max_features: int = 8192
    vocab_tree: str | None = None
    keep_size: bool = False
    threads: int = -1

    def __post_init__(self) -> None:
        _choice("registration.matcher", self.matcher, get_args(Matcher))
        _choice("registration.mapper", self.mapper, get_args(Mapper))
        _choice("registration.camera_sharing", self.camera_sharing, CAMERA_SHARING)
        _count("registration.max_features", self.max_features, 1)
        if isinstance(self.threads, bool) or not isinstance(self.threads, int) or self.threads in (0,) \
                or self.threads < -1:
            raise ConfigError("registration.threads must be -1 (all cores) or a positive integer; "
                              f"got {self.threads!r}")


@dataclass(frozen=True)
class DetectConfig:
    """Settings of a change-detection run.

    Defaults that are the paper's: the iteration counts (7000 / 3000 / 3000), ``masks="fs"``, stage 4
    and the alpha filter on, ``change_sh_degree=0``, ``change_opacity_init=0.1``, ``sh_degree=3``.
    Defaults that differ from the paper, each measured on the synthetic suite (docs/DESIGN.md and
    CHANGELOG.md say why): ``features`` (EfficientNet-Lite0: the paper's DINOv2 ViT-L weights are
    not obtainable offline), ``change_target="binary"``, ``hull_seeds=True``,
    ``init_points="interpolated"``, ``max_gaussians="auto"``, ``change_lr=None`` (the paper's rate,
    scaled up when a run has fewer change steps than the paper) and ``change_schedule="restart"``.

    Attributes
    ----------
    ref_iterations, change_iterations : int
        Steps of stage 1 (3DGS_ref) and stage 3 (Change-3DGS_inf), each >= 1 (paper: 7000, 3000).
    aug_iterations : int
        Steps of stage 4, the augmented change fine-tune (paper: 3000; 0 skips the stage).
    masks : str
        Candidate masks supervising the change stream: ``"fs"`` (M_F·M_S), ``"f"``, ``"s"`` or
        ``"external:DIR"`` (per-view masks of another method, matched by file stem).
    features : str
        Feature extractor of M_F: ``efficientnet_lite0`` or ``dinov2_vitl14`` (the paper's),
        ``dinov2_vitb14``, ``dinov2_vits14`` (:func:`splatkit.features.available_extractors`).
    weights : str, optional
        Local weights file or folder of the extractor.
    feature_size : int
        Side of the square, in pixels, every image is resized to for the feature extractor (518, the
        authors' DINOv2 input: a 37x37 patch grid; EfficientNet-Lite0 gives 33x33 at stride 16). Smaller
        is faster and coarser (224: about 5x less feature work); DINOv2 needs a multiple of 14.
    augment : bool
        Stage 4 on/off (``--no-aug``).
    alpha_filter : bool
        Keep change only where 3DGS_ref's alpha is >= 0.5 (``--no-alpha`` turns it off).
    change_sh_degree : int
        SH degree of c̃, 0..3 (paper: 0; its ablation uses 0..3).
    change_value_init : float
        Initial c̃, in (0, 1). 0.5 is the zero SH coefficient and the decision boundary: with c̃'s
        small learning rate a value starting at 0 could not reach 0.5 within the paper's 6000 change
        steps, while from 0.5 the sign of the first Adam steps decides the mask.
    change_opacity_init : float
        Initial α̃, in (0, 1) (paper: 0.1).
    change_target : {"binary", "continuous"}
        What the change stream is fitted to: ``1(M >= 0.5)`` of the supervising masks, or the masks
        themselves (M_FS is 0 or in [0.5, 1]; the L1 term then pulls a changed pixel's change down to
        its mask value and the multi-view consensus lands at the 0.5 cut). The authors' code behaves
        like the binary target: it reads the saved masks back as 0..255, which the change stream never
        reaches, so its L1 term only pushes a marked pixel up.
    change_schedule : {"restart", "continue"}
        ``"restart"``: the change stage starts a fresh 3DGS schedule; ``"continue"``: it takes the steps
        after 3DGS_ref's of one schedule (position lr decaying on, densification from the first step),
        as the authors' code resumes the reference checkpoint.
    hull_seeds : bool
        Add Gaussians, before the change stage, in the reference's free space that the candidate masks
        mark in most views (:mod:`splatkit.change_seeds`): an added object need not grow out of the
        surface behind it.
    change_lr : float, optional
        Learning rate of c̃. ``None``: the paper's (SH dc lr / 20 = 1.25e-4) times
        ``max(1, 6000 / (change_iterations + aug_iterations))``, which keeps c̃'s reach at the paper's
        6000 change steps when a run has fewer.
    relight : {"gain", "none", "affine", "sh"}
        Relight the rendered model to the lighting of the photos it is compared with before the candidate
        masks (:mod:`splatkit.relight`; geometry frozen, a robust loss). ``"none"`` is the paper's; the
        default ``"gain"`` differs from it because the synthetic suite measures it better: final mIoU
        0.381 -> 0.404 on the 20 PASLCD-like instances (same lighting 0.409 -> 0.405, other lighting
        0.353 -> 0.402) and 0.367 -> 0.385 under the harsh relighting (``benchmarks/results/suite`` vs
        ``benchmarks/results/suite_ds2_interpolated_seeds``), by far fewer false positives; it lowers the
        recall of every change type, of decals most (removed decals 0.55 -> 0.22), so ``"none"`` suits
        changes of paint and labels (``benchmarks/results/change_types``).
    sh_degree : int
        SH degree of the RGB colours, 0..3.
    init_points : {"interpolated", "sparse", "auto"}
        Initial points of 3DGS_ref: the model's points plus points interpolated on the surfaces between
        them (:mod:`splatkit.init_points`), the model's points only (as 3DGS and the paper), or
        interpolated for an instance that ``splatkit register`` wrote and sparse otherwise.
    max_gaussians : int, "auto" or None
        Densification stops growing beyond this count. ``"auto"``: one Gaussian per pixel of a
        reference image (:data:`AUTO_GAUSSIANS_PER_PIXEL`); ``None``: unlimited, as 3DGS.
    downscale : float or "auto"
        Image downscale factor at load time. ``"auto"``: the smallest integer K with
        width / K <= 320 (:data:`AUTO_DOWNSCALE_WIDTH`; the paper trains PASLCD at 1/8, about 240x135).
    seed : int
        Seed of every random choice (initialisation, SSIM blur, densification).
    backend : {"auto", "torch", "numba", "gsplat"}
        Rasterizer (``"auto"``: numba on the CPU, gsplat on CUDA when installed, torch otherwise).
    device : {"cpu", "cuda", "auto"}
        Where tensors and optimiser state live (``"auto"``: CUDA when available).
    registration : RegistrationConfig
        Registration of raw photo folders (unused for a posed instance).
    """

    ref_iterations: int = 7000
    change_iterations: int = 3000
    aug_iterations: int = 3000
    masks: MaskKind = "fs"
    features: str = "efficientnet_lite0"
    weights: str | None = None
    feature_size: int = 518
    augment: bool = True
    alpha_filter: bool = True
    change_sh_degree: int = 0
    change_value_init: float = 0.5
    change_opacity_init: float = 0.1
    change_target: ChangeTarget = "binary"
    change_schedule: ChangeSchedule = "restart"
    hull_seeds: bool = True
    change_lr: float | None = None
    relight: Relight = "gain"
    sh_degree: int = 3
    init_points: InitPoints = "interpolated"
    max_gaussians: int | Literal["auto"] | None = "auto"
    downscale: float | Literal["auto"] = "auto"
    seed: int = 0
    backend: Backend = "auto"
    device: Device = "cpu"
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)

    def __post_init__(self) -> None:
        from splatkit.features import available_extractors

        _count("ref_iterations", self.ref_iterations, 1)
        _count("change_iterations", self.change_iterations, 1)
        _count("aug_iterations", self.aug_iterations, 0)
        if not isinstance(self.masks, str) or (self.masks not in MASK_KINDS and not self.masks.startswith("external:")):
            raise ConfigError(f"masks must be one of {', '.join(MASK_KINDS)} or external:DIR; got {self.masks!r}")
        if self.masks.startswith("external:") and not self.masks.split(":", 1)[1]:
            raise ConfigError("masks=external:DIR needs the folder of the external masks after the colon")
        _choice("features", self.features, tuple(available_extractors()))
        _count("feature_size", self.feature_size, 32)
        if self.features.startswith("dinov2") and self.feature_size % 14:
            raise ConfigError(f"feature_size must be a multiple of 14 for {self.features} (its patch size); "
                              f"got {self.feature_size}")
        _choice("init_points", self.init_points, INIT_POINTS)
        _choice("change_target", self.change_target, CHANGE_TARGETS)
        _choice("change_schedule", self.change_schedule, CHANGE_SCHEDULES)
        _choice("backend", self.backend, BACKENDS)
        _choice("relight", self.relight, RELIGHT_MODES)
        _choice("device", self.device, DEVICES)
        for name in ("change_sh_degree", "sh_degree"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 3:
                raise ConfigError(f"{name} must be an integer in 0..3; got {value!r}")
        _fraction("change_value_init", self.change_value_init)
        _fraction("change_opacity_init", self.change_opacity_init)
        if self.change_lr is not None and not (isinstance(self.change_lr, (int, float)) and self.change_lr > 0
                                               and math.isfinite(self.change_lr)):
            raise ConfigError(f"change_lr must be a positive number or None; got {self.change_lr!r}")
        if not (self.max_gaussians in ("auto", None) or (isinstance(self.max_gaussians, int)
                                                            and not isinstance(self.max_gaussians, bool)
                                                            and self.max_gaussians > 0)):
            raise ConfigError(f"max_gaussians must be a positive integer, 'auto' or None; got {self.max_gaussians!r}")
        if not (self.downscale == "auto" or (isinstance(self.downscale, (int, float))
                                             and not isinstance(self.downscale, bool)
                                             and math.isfinite(self.downscale) and self.downscale > 0)):
            raise ConfigError(f"downscale must be a positive number or 'auto'; got {self.downscale!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ConfigError(f"seed must be an integer; got {self.seed!r}")
        if isinstance(self.registration, dict):  # from a TOML table
            object.__setattr__(self, "registration", _from_mapping(RegistrationConfig, self.registration,
                                                                   "registration"))
        if not isinstance(self.registration, RegistrationConfig):
            raise ConfigError(f"registration must be a RegistrationConfig; got {type(self.registration).__name__}")

    # ------------------------------------------------------------------------------------ resolution
    def resolved(self, instance: Any) -> DetectConfig:
        """This configuration with ``init_points`` and ``max_gaussians`` decided for a loaded ``instance``."""
        out = self
        if self.init_points == "auto":
            registered = (Path(instance.root) / "registration.json").is_file()
            out = replace(out, init_points="interpolated" if registered else "sparse")
        if self.max_gaussians == "auto":
            views = instance.reference or instance.inference
            pixels = views[0].camera.width * views[0].camera.height if views else 0
            out = replace(out, max_gaussians=max(1, round(AUTO_GAUSSIANS_PER_PIXEL * pixels)))
        return out

    def downscale_for(self, image_width: int) -> float:
        """The downscale factor for images ``image_width`` pixels wide (resolves ``"auto"``)."""
        if self.downscale != "auto":
            return float(self.downscale)
        return float(max(1, math.ceil(image_width / AUTO_DOWNSCALE_WIDTH)))

    @property
    def effective_change_lr(self) -> float:
        """The c̃ learning rate used (see ``change_lr``)."""
        from splatkit.train import TrainConfig

        if self.change_lr is not None:
            return float(self.change_lr)
        steps = self.change_iterations + (self.aug_iterations if self.augment else 0)
        return TrainConfig().change_lr * max(1.0, PAPER_CHANGE_STEPS / max(steps, 1))

    def train_config(self, stage: str):
        """The optimiser settings (:class:`splatkit.train.TrainConfig`) of ``"reference"``, ``"change"`` or
        ``"augment"``; ``max_gaussians`` must be resolved first (:meth:`resolved`)."""
        from splatkit.train import TrainConfig

        if self.max_gaussians == "auto":
            raise ConfigError("DetectConfig.train_config: resolve max_gaussians='auto' with .resolved(instance) first")
        base = TrainConfig(max_sh_degree=self.sh_degree, max_gaussians=self.max_gaussians, seed=self.seed,
                           backend=self.backend, change_lr=self.effective_change_lr)
        if hasattr(base, "device"):
            base = replace(base, device=self.device)
        if stage == "reference":
            return replace(base, iterations=self.ref_iterations)
        if stage == "change":
            # Continues from a converged 3DGS_ref: full SH degree from the start.
            start = self.ref_iterations if self.change_schedule == "continue" else 0
            return replace(base, iterations=self.change_iterations, sh_degree_start=self.sh_degree, start_step=start)
        if stage == "augment":
            return replace(base, iterations=self.aug_iterations, train_colors=False, densify=False)
        raise ConfigError(f"unknown stage {stage!r}; choose reference, change or augment")

    # ------------------------------------------------------------------------------------ files
    def to_dict(self) -> dict[str, Any]:
        """Plain ``dict`` of every field (``registration`` as a nested dict)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], *, base: DetectConfig | None = None,
                  source: str = "config") -> DetectConfig:
        """A configuration from ``values`` (e.g. a parsed TOML file) over ``base`` (default: the defaults).

        Unknown keys raise :class:`~splatkit.errors.ConfigError` naming the key and ``source``.
        """
        base = base or cls()
        values = dict(values)
        if isinstance(values.get("registration"), dict):
            values["registration"] = _from_mapping(RegistrationConfig, values["registration"],
                                                   f"{source} [registration]", base=base.registration)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"{source}: unknown DetectConfig field(s) {', '.join(unknown)}; "
                              f"known: {', '.join(sorted(known))}")
        return replace(base, **values)

    @classmethod
    def from_toml(cls, path: str | Path, *, base: DetectConfig | None = None) -> DetectConfig:
        """Read a TOML file of DetectConfig fields (and a ``[registration]`` table)."""
        from splatkit.errors import InputError, MissingInputError

        try:
            import tomllib
        except ModuleNotFoundError:  # Python 3.10
            import tomli as tomllib  # type: ignore[no-redef]

        path = Path(path)
        if not path.is_file():
            raise MissingInputError(f"config file not found: {path}")
        try:
            values = tomllib.loads(path.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
            raise InputError(f"{path}: not a valid TOML file ({err}); `splatkit detect --print-config` "
                             "writes a valid one") from None
        values = {k: (None if v == "none" and k in ("max_gaussians", "weights", "change_lr") else v)
                  for k, v in values.items()}
        return cls.from_dict(values, base=base, source=str(path))

    def to_toml(self) -> str:
        """The configuration as TOML (``None`` written as ``"none"``), readable by :meth:`from_toml`."""
        lines = ["# splatkit detect configuration (splatkit detect --config FILE.toml)"]
        tables = []
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if dataclasses.is_dataclass(value):
                assert not isinstance(value, type)  # a field value, not a class
                tables.append(f"\n[{f.name}]")
                tables += [f"{k} = {toml_value(v)}" for k, v in dataclasses.asdict(value).items()]
            else:
                lines.append(f"{f.name} = {toml_value(value)}")
        return "\n".join(lines + tables) + "\n"


def toml_value(value: Any) -> str:
    """``value`` as a TOML literal; ``None`` is written ``"none"``, which :meth:`DetectConfig.from_toml` reads back."""
    if value is None:
        return '"none"'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def _from_mapping(cls, values: dict[str, Any], source: str, base=None):
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"{source}: unknown field(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    values = {k: (None if v == "none" else v) for k, v in values.items()}
    return replace(base, **values) if base is not None else cls(**values)


__all__ = [
    "DetectConfig", "RegistrationConfig", "MASK_KINDS", "INIT_POINTS", "CHANGE_TARGETS", "CHANGE_SCHEDULES",
    "BACKENDS", "DEVICES", "CAMERA_SHARING", "RELIGHT_MODES", "AUTO_GAUSSIANS_PER_PIXEL", "PAPER_CHANGE_STEPS",
    "AUTO_DOWNSCALE_WIDTH",
]
