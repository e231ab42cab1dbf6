"""The MV-3DCD change pipeline.

- :mod:`~splatkit.change.config`: :class:`DetectConfig` (every setting, validated) and
  :class:`RegistrationConfig`.
- :mod:`~splatkit.change.stages`: the five stages, each a function (3DGS_ref, candidate masks,
  Change-3DGS_inf, augmentation, rendering masks at any camera).
- :mod:`~splatkit.change.cache`: stage outputs under ``RUN/cache`` with stamps of their inputs.
- :mod:`~splatkit.change.pipeline`: :class:`Pipeline`, the stages composed with the cache.
"""

from splatkit.change.cache import instance_fingerprint, views_fingerprint
from splatkit.change.config import (
    AUTO_GAUSSIANS_PER_PIXEL,
    CHANGE_SCHEDULES,
    CHANGE_TARGETS,
    INIT_POINTS,
    MASK_KINDS,
    PAPER_CHANGE_STEPS,
    DetectConfig,
    RegistrationConfig,
)
from splatkit.change.pipeline import Pipeline, PipelineResult
from splatkit.change.stages import (
    ChangeMaps,
    add_hull_seeds,
    augment,
    change_targets,
    check_capture,
    compare,
    fit_change,
    fit_reference,
    inference_candidates,
    reference_extent,
    render_masks,
    render_views,
    supervision,
    train_views,
)

__all__ = [
    "DetectConfig", "RegistrationConfig", "ChangeMaps", "Pipeline", "PipelineResult", "fit_reference",
    "inference_candidates", "fit_change", "augment", "render_masks", "render_views", "compare", "supervision",
    "change_targets", "check_capture", "reference_extent", "instance_fingerprint", "views_fingerprint",
    "train_views", "add_hull_seeds", "MASK_KINDS", "INIT_POINTS", "CHANGE_TARGETS", "CHANGE_SCHEDULES",
    "AUTO_GAUSSIANS_PER_PIXEL",
    "PAPER_CHANGE_STEPS",
]
