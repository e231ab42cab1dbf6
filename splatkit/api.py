"""The library's front door: :func:`detect` on a posed instance or on two raw photo folders.

>>> import splatkit
>>> result = splatkit.detect("before/", "after/", out="runs/mine")            # doctest: +SKIP
>>> result.maps.binary.shape                                                # (B, H, W)  # doctest: +SKIP
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from splatkit.change import DetectConfig, Pipeline, PipelineResult, check_capture
from splatkit.datasets.paslcd import Instance, load_instance
from splatkit.errors import ConfigError, MissingInputError


@dataclass
class DetectResult(PipelineResult):
    """What :func:`detect` produced: the models, masks and metrics of one run.

    Attributes
    ----------
    g_ref, g_change, g_final : Gaussians
        3DGS_ref, Change-3DGS_inf after stage 3, and the final change-aware model.
    rendered : (B, H, W, 3) float32
        3DGS_ref rendered at the inference poses.
    inf_masks, ref_masks : CandidateMasks
        Candidate masks of the inference views and (with stage 4) of the reference views.
    maps : ChangeMaps
        Final change map, alpha and binary mask of every inference view, (B, H, W) float32.
    stage_seconds : dict[str, float]
        Seconds per stage (0 for a stage read from the cache).
    run_dir : Path
        The run folder (layout: :mod:`splatkit.report`).
    instance : Instance
        The loaded instance (for raw folders, the registered one under ``run_dir/instance``).
    config : DetectConfig
        The resolved configuration.
    summary : dict
        What ``run_dir/metrics.json`` holds.
    """

    run_dir: Path
    instance: Instance
    config: DetectConfig
    summary: dict

    @property
    def metrics(self) -> pd.DataFrame | None:
        """One row per method (mIoU, mF1, mean FP / FN pixels), or None without ground truth."""
        methods = self.summary.get("methods")
        return pd.DataFrame(methods) if methods else None


def resolve_downscale(config: DetectConfig, instance_dir: Path) -> float:
    """``config.downscale`` for the instance at ``instance_dir`` (``"auto"`` reads the widest camera)."""
    if config.downscale != "auto":
        return float(config.downscale)
    from splatkit.datasets.colmap import read_model

    cams = read_model(instance_dir / "sparse" / "0").cameras
    return config.downscale_for(max(c.width for c in cams) if cams else 320)


def register_folders(ref_dir: str | os.PathLike, inf_dir: str | os.PathLike, out: Path, config: DetectConfig,
                     *, progress: bool = True) -> Path:
    """Register two raw photo folders into ``out`` (a PASLCD instance) unless a finished registration is there.

    Returns the instance folder. Unregistered inference images are reported on stderr and skipped.
    """
    from splatkit.sfm import register

    if (out / "registration.json").is_file() and (out / "sparse" / "0").is_dir():
        if progress:
            print(f"[register] reusing the registration in {out} (delete it to register again)", file=sys.stderr)
        return out
    reg = config.registration
    result = register(ref_dir, inf_dir, out, matcher=reg.matcher, mapper=reg.mapper, camera_model=reg.camera_model,
                      camera_sharing=reg.camera_sharing, max_features=reg.max_features, vocab_tree=reg.vocab_tree,
                      num_threads=reg.threads, keep_size=reg.keep_size, seed=config.seed, progress=progress)
    skipped = result.unregistered("inference")
    if skipped:
        print(f"warning: {len(skipped)} inference image(s) did not register and are skipped: {', '.join(skipped)}",
              file=sys.stderr)
    return result.instance_dir


def detect(source: str | os.PathLike, inf_dir: str | os.PathLike | None = None, *, out: str | os.PathLike,
           config: DetectConfig | None = None, progress: bool = True, skip_unposed: bool = False) -> DetectResult:
    """Find what changed: the whole MV-3DCD pipeline, from photos or a posed instance to masks and metrics.

    Parameters
    ----------
    source : str or Path
        A PASLCD-layout instance folder (``images/`` with inference names containing ``test``,
        ``sparse/0``), or, with ``inf_dir``, the folder of raw reference ("before") photos.
    inf_dir : str or Path, optional
        Raw inference ("after") photos. Both folders are registered with pycolmap into
        ``out/instance`` first (``config.registration``); a finished registration there is reused.
    out : str or Path
        Run folder: stage caches (``cache/``), masks, grids, models and ``metrics.json``
        (:mod:`splatkit.report`). Re-running with the same inputs resumes from the last finished stage.
    config : DetectConfig, optional
        Every setting (default: ``DetectConfig()``).
    progress : bool
        Progress bars.
    skip_unposed : bool
        Skip images without a pose in the model instead of failing (always on for raw folders).

    Returns
    -------
    DetectResult

    Raises
    ------
    SplatkitError
        Bad input or options (missing folders, images the pipeline cannot take, another process on
        ``out``): raised before any training starts, naming the file or option.
    """
    from splatkit.change.stages import config_extractor
    from splatkit.report import write_outputs
    from splatkit.runlock import run_lock

    config = config or DetectConfig()
    if not isinstance(config, DetectConfig):
        raise ConfigError(f"config must be a DetectConfig, got {type(config).__name__}")
    out = Path(out)
    source = Path(source)
    if not source.is_dir():
        what = "reference photo folder" if inf_dir is not None else "instance folder"
        raise MissingInputError(f"{what} not found: {source}")
    config_extractor(config)  # finds the extractor's weights: a missing file fails here, not after the reference
    out.mkdir(parents=True, exist_ok=True)
    with run_lock(out):
        if inf_dir is not None:
            if not Path(inf_dir).is_dir():
                raise MissingInputError(f"inference photo folder not found: {inf_dir}")
            instance_dir, skip_unposed = register_folders(source, inf_dir, out / "instance", config,
                                                          progress=progress), True
        else:
            instance_dir = source
        downscale = resolve_downscale(config, instance_dir)
        instance = load_instance(instance_dir, downscale=downscale, skip_unposed=skip_unposed)
        check_capture(instance)
        config = config.__class__.from_dict({"downscale": downscale}, base=config).resolved(instance)
        result = Pipeline(instance, out, config, progress=progress).run()
        summary = write_outputs(result, instance, out, config)
    return DetectResult(**vars(result), run_dir=out, instance=instance, config=config, summary=summary)


__all__ = ["detect", "DetectResult", "register_folders", "resolve_downscale"]
