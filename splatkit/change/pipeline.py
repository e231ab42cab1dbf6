"""``Pipeline``: the five stages for one instance, each cached under the run folder.

A stage is skipped on re-run when the stamp next to its output records the same inputs
(configuration, upstream stage, instance fingerprint), so an interrupted run resumes from the last
finished stage.
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from splatkit.change.cache import (
    StageCache,
    load_masks,
    save_array,
    save_masks,
    stage_key,
    targets_digest,
    views_fingerprint,
)
from splatkit.change.config import DetectConfig
from splatkit.change.stages import (
    ChangeMaps,
    augment,
    check_capture,
    config_extractor,
    fit_change,
    fit_reference,
    inference_candidates,
    render_masks,
    supervision,
)
from splatkit.datasets.paslcd import Instance
from splatkit.eval import THRESHOLD
from splatkit.features import INPUT_SIZE
from splatkit.gaussians import Gaussians
from splatkit.masks import CandidateMasks

#: Fields left out of the change stage's key: they change neither what it computes nor its random draws, or
#: (``relight``, ``feature_size``) they reach it only through the candidate masks, whose digest is in the key.
_NOT_IN_KEYS = ("masks", "augment", "alpha_filter", "downscale", "device", "registration", "relight",
                "feature_size")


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
    """Runs the stages for one instance into ``run_dir``, reusing every stage whose inputs are unchanged.

    Parameters
    ----------
    instance : Instance
        A loaded instance (:func:`splatkit.load_instance`).
    run_dir : str or Path
        Run folder; stage outputs go to ``run_dir/cache``.
    config : DetectConfig, optional
    progress : bool
        Progress bars and cache messages.
    """

    def __init__(self, instance: Instance, run_dir: str | os.PathLike, config: DetectConfig | None = None,
                 *, progress: bool = True):
        self.instance = instance
        self.run_dir = Path(run_dir)
        self.config = config or DetectConfig()
        self.progress = progress
        self.cache = StageCache(self.run_dir)
        self._extractor = None

    @property
    def extractor(self):
        if self._extractor is None:
            self._extractor = config_extractor(self.config)
        return self._extractor

    def _stage(self, stage, key, files, compute, load, seconds):
        if self.cache.hit(stage, key, *files):
            if self.progress:
                tqdm.write(f"[{stage}] cached ({self.cache.seconds(stage)} s when computed)")
            seconds[stage] = 0.0
            return load()
        start = time.perf_counter()
        value = compute()
        seconds[stage] = time.perf_counter() - start
        self.cache.done(stage, key, seconds[stage])
        return value

    def run(self) -> PipelineResult:
        """Run (or load) every stage and render the final masks at the inference cameras."""
        check_capture(self.instance)
        self.extractor  # noqa: B018  # finds the extractor's weights: a missing file fails before any training
        cfg, inst, c = self.config.resolved(self.instance), self.instance, self.cache.dir
        seconds: dict[str, float] = {}
        # 3DGS_ref depends on the reference capture only: experiments that vary the inference set reuse it.
        ref_fingerprint = views_fingerprint(inst.reference, inst.points)
        inf_fingerprint = views_fingerprint(inst.inference)
        geometry = {k: v for k, v in asdict(cfg).items() if k not in _NOT_IN_KEYS}

        def save_model(g, path):
            g.save_ply(path)
            return g

        # The sparse init stays out of the key so caches written before the option keep their key.
        init = () if cfg.init_points == "sparse" else (cfg.init_points,)
        ref_key = stage_key("reference", ref_fingerprint, cfg.ref_iterations, cfg.sh_degree, cfg.max_gaussians,
                            cfg.seed, *init)
        g_ref = self._stage("reference", ref_key, [c / "reference.ply"],
                            lambda: save_model(fit_reference(inst, cfg, progress=self.progress), c / "reference.ply"),
                            lambda: Gaussians.load_ply(c / "reference.ply"), seconds)

        relight = () if cfg.relight == "none" else (cfg.relight,)  # caches made without the option keep their key
        size = () if cfg.feature_size == INPUT_SIZE else (cfg.feature_size,)  # likewise
        cand_key = stage_key("candidates", ref_key, inf_fingerprint, cfg.features, cfg.weights, cfg.seed, *relight,
                             *size)

        def candidates():
            rendered, _, masks = inference_candidates(g_ref, inst, cfg, self.extractor)
            save_array(c / "rendered_inference.npy", rendered)
            save_masks(c / "inference_masks.npz", masks)
            return rendered, masks

        rendered, inf_masks = self._stage(
            "candidates", cand_key, [c / "rendered_inference.npy", c / "inference_masks.npz"], candidates,
            lambda: (np.load(c / "rendered_inference.npy"), load_masks(c / "inference_masks.npz")), seconds)
        targets = supervision(inf_masks, cfg, inst.inference)
        if not (targets >= THRESHOLD).any():
            warnings.warn(f"{inst.name}: the candidate masks are empty in every inference view; the change model "
                          "will predict no change", stacklevel=2)

        change_key = stage_key("change", cand_key, cfg.masks, cfg.change_iterations, cfg.change_sh_degree,
                               cfg.change_value_init, cfg.change_opacity_init, cfg.effective_change_lr,
                               targets_digest(targets), geometry)
        g_change = self._stage(
            "change", change_key, [c / "change.ply"],
            lambda: save_model(fit_change(g_ref, inst, targets, cfg, progress=self.progress), c / "change.ply"),
            lambda: Gaussians.load_ply(c / "change.ply"), seconds)

        g_final, ref_masks = g_change, None
        if cfg.augment and cfg.aug_iterations > 0:
            aug_key = stage_key("augment", change_key, cfg.aug_iterations, *relight, *size)  # change_key: change_target

            def augmented():
                g, masks = augment(g_change, inst, targets, cfg, extractor=self.extractor, progress=self.progress)
                save_masks(c / "reference_masks.npz", masks)
                return save_model(g, c / "augmented.ply"), masks

            g_final, ref_masks = self._stage(
                "augment", aug_key, [c / "augmented.ply", c / "reference_masks.npz"], augmented,
                lambda: (Gaussians.load_ply(c / "augmented.ply"), load_masks(c / "reference_masks.npz")), seconds)

        start = time.perf_counter()
        maps = render_masks(g_final, [v.camera for v in inst.inference], alpha_filter=cfg.alpha_filter,
                            reference=g_ref, backend=cfg.backend, device=cfg.device)
        seconds["render"] = time.perf_counter() - start
        return PipelineResult(g_ref, g_change, g_final, rendered, inf_masks, ref_masks, maps, seconds)


__all__ = ["Pipeline", "PipelineResult"]
