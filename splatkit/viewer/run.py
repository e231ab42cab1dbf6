"""A finished run folder, read into one object: models, cameras and photos, and where the scene is.

Reads only what ``splatkit detect`` writes (``change_3dgs.ply``, ``reference_3dgs.ply``,
``metrics.json``, ``masks/``) plus the instance folder ``metrics.json`` names, so nothing is
recomputed.
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from splatkit.cameras import Camera
from splatkit.datasets.paslcd import Instance, View, load_instance
from splatkit.errors import InputError, MissingInputError
from splatkit.gaussians import Gaussians
from splatkit.viewer.paths import SceneFrame, scene_frame

CHANGE_PLY = "change_3dgs.ply"
REFERENCE_PLY = "reference_3dgs.ply"
METRICS_JSON = "metrics.json"


@dataclass
class ViewerRun:
    """What the viewer and the videos need from a run.

    Attributes
    ----------
    root : Path
        The run folder.
    change_model : Gaussians
        Change-3DGS_inf (``change_3dgs.ply``), with change channels.
    reference_model : Gaussians or None
        3DGS_ref (``reference_3dgs.ply``); its alpha filters masks at new viewpoints.
    instance : Instance
        The instance the run was made from, at the run's resolution.
    frame : SceneFrame
        Scene centre, up direction and orbit radius of the capture.
    true_boxes_path : Path or None
        ``scene.json`` of a synthetic instance (true change boxes), when present.
    """

    root: Path
    change_model: Gaussians
    reference_model: Gaussians | None
    instance: Instance
    frame: SceneFrame
    true_boxes_path: Path | None

    @property
    def reference_views(self) -> list[View]:
        return self.instance.reference

    @property
    def inference_views(self) -> list[View]:
        return self.instance.inference

    @property
    def template(self) -> Camera:
        """The camera whose size and field of view generated path frames take (first inference camera)."""
        views = self.instance.inference or self.instance.reference
        return views[0].camera


def resolve_run_dir(run_or_result) -> Path:
    """The run folder of a path or of an object with a ``run_dir`` attribute (``splatkit.detect``'s result)."""
    if isinstance(run_or_result, (str, os.PathLike)):
        return Path(run_or_result)
    run_dir = getattr(run_or_result, "run_dir", None)
    if run_dir is None:
        raise InputError(f"view: expected a run folder (written by `splatkit detect`) or a detect result, "
                         f"got {type(run_or_result).__name__}")
    return Path(run_dir)


def _from_memory(run_or_result) -> ViewerRun | None:
    """A ViewerRun of an in-memory result (``splatkit.detect``'s, or a notebook ``Run``), None for anything else."""
    result = getattr(run_or_result, "result", run_or_result)
    instance = getattr(run_or_result, "instance", None)
    change_model = getattr(result, "g_final", None)
    if not isinstance(instance, Instance) or not isinstance(change_model, Gaussians):
        return None
    reference_model = getattr(result, "g_ref", None)
    root = Path(getattr(run_or_result, "run_dir", "."))
    scene_json = instance.root / "scene.json"
    return ViewerRun(root, change_model.detach(), reference_model, instance,
                     scene_frame(instance.cameras, change_model.means.detach().numpy()),
                     scene_json if scene_json.is_file() else None)


def is_run_dir(path: str | os.PathLike) -> bool:
    """True for a folder holding a run's ``change_3dgs.ply`` and ``metrics.json``."""
    path = Path(path)
    return path.is_dir() and (path / CHANGE_PLY).is_file() and (path / METRICS_JSON).is_file()


def _read_metrics(root: Path) -> dict:
    metrics = root / METRICS_JSON
    if not root.is_dir():
        raise MissingInputError(f"{root}: no such run folder (make one with `splatkit detect INSTANCE --out RUN`)")
    for needed in (CHANGE_PLY, METRICS_JSON):
        if not (root / needed).is_file():
            raise MissingInputError(f"{root}: no {needed}; is this a folder written by `splatkit detect`? "
                                    "(re-run detect to finish it)")
    try:
        doc = json.loads(metrics.read_text())
    except json.JSONDecodeError as err:
        raise InputError(f"{metrics}: not valid JSON ({err}); re-run `splatkit detect` to rewrite it") from err
    if "instance_dir" not in doc:
        raise InputError(f"{metrics}: no 'instance_dir' (the instance folder with images/ and sparse/0); "
                         "re-run `splatkit detect` with this version")
    return doc


def _instance_dir(root: Path, metrics: dict) -> Path:
    instance_dir = Path(metrics["instance_dir"])
    if not instance_dir.is_absolute() and not instance_dir.is_dir():
        instance_dir = root / instance_dir
    if not (instance_dir / "sparse" / "0").is_dir():
        raise MissingInputError(f"{root / METRICS_JSON}: instance_dir {instance_dir} has no sparse/0; the run's "
                                "cameras and photos live there (move the instance back or edit instance_dir)")
    return instance_dir


def run_downscale(root: Path, metrics: dict, full_size: Camera) -> float:
    """The run's image downscale: ``config["downscale"]``, else the full camera size over a written mask's size."""
    value = metrics.get("config", {}).get("downscale")
    if isinstance(value, (int, float)) and value > 0:
        return float(value)
    masks = sorted((root / "masks" / "binary").glob("*.png"))
    if not masks:
        return 1.0
    from PIL import Image

    with Image.open(masks[0]) as im:
        width = im.size[0]
    return full_size.width / width


def _load_instance_quietly(instance_dir: Path, downscale: float) -> Instance:
    with warnings.catch_warnings():
        # Missing gt masks or unposed images were reported when the run was made.
        warnings.simplefilter("ignore")
        return load_instance(instance_dir, downscale=downscale, skip_unposed=True)


def load_run(run_or_result) -> ViewerRun:
    """Read a finished run folder.

    Parameters
    ----------
    run_or_result : path, detect result or notebook Run
        A folder written by ``splatkit detect`` (or ``splatkit demo``); or an in-memory result with
        ``g_final``, ``g_ref`` and ``instance`` (:func:`splatkit.detect`'s, or a
        :class:`splatkit.notebook.Run`), used as it is.

    Raises
    ------
    MissingInputError
        No such folder, no ``change_3dgs.ply`` / ``metrics.json``, or the instance folder is gone.
    InputError
        ``metrics.json`` is unreadable, or ``change_3dgs.ply`` has no change channels.
    """
    if not isinstance(run_or_result, (str, os.PathLike)):
        in_memory = _from_memory(run_or_result)
        if in_memory is not None:
            return in_memory
    root = resolve_run_dir(run_or_result)
    metrics = _read_metrics(root)
    instance_dir = _instance_dir(root, metrics)
    change_model = Gaussians.load_ply(root / CHANGE_PLY)
    if not change_model.has_change:
        raise InputError(f"{root / CHANGE_PLY}: no change attributes (change_0, change_opacity); it is not the "
                         "change-aware model `splatkit detect` writes")
    reference_path = root / REFERENCE_PLY
    reference_model = Gaussians.load_ply(reference_path) if reference_path.is_file() else None
    full = _load_instance_quietly(instance_dir, 1.0)
    if not full.inference and not full.reference:
        raise InputError(f"{instance_dir}: no posed views in sparse/0")
    downscale = run_downscale(root, metrics, (full.inference or full.reference)[0].camera)
    instance = full if downscale == 1.0 else _load_instance_quietly(instance_dir, downscale)
    frame = scene_frame(instance.cameras, change_model.means.numpy())
    scene_json = instance_dir / "scene.json"
    return ViewerRun(root, change_model, reference_model, instance, frame,
                     scene_json if scene_json.is_file() else None)


def thumbnail(image: np.ndarray, max_width: int = 160) -> np.ndarray:
    """(h, w, 3) uint8 copy of a (H, W, 3) float image in [0, 1], at most ``max_width`` wide (nearest)."""
    step = max(1, int(np.ceil(image.shape[1] / max_width)))
    return (np.clip(image[::step, ::step], 0, 1) * 255).round().astype(np.uint8)
