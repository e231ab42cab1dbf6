"""Generate synthetic change-detection suites in PASLCD's layout with exact ground truth.

For each scene: one inference capture of the post-change scene (shared by both instances, as in
PASLCD) and, per instance, an independent reference capture of the pre-change scene; Instance_1's
reference has the inference lighting, Instance_2's a different one. With ``lighting="harsh"`` a third
instance, Instance_3, re-photographs Instance_1's reference capture (same cameras, same 3D points)
under a harsh relighting (:func:`~splatkit.synth.lighting.harsh_lighting`: the dominant light's
direction and colour and the ambient level all change, so cast shadows move), so Instance_3 against
Instance_1 measures the lighting alone. Every folder is written to a temporary name and renamed when
complete.
"""

from __future__ import annotations

import copy
import json
import shutil
import tempfile
import zlib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ..cameras import Camera
from ..datasets.colmap import write_text_model
from ..datasets.images import save_image, save_mask, to_uint8
from .capture import Trajectory
from .lighting import LIGHTING_CHANGE, Lighting, harsh_lighting, lighting_difference, random_lighting
from .render import Tracer, render_ids, render_image
from .scene import PASLCD_SCENES, Scene, build_scene

FORMAT_VERSION = 1


@dataclass(frozen=True)
class SuiteConfig:
    """What a suite contains: scenes, views per capture, instances, default image size."""

    scenes: tuple[str, ...]
    n_reference: int
    n_inference: int
    instances: int
    size: tuple[int, int]
    n_points: int = 4000
    change_types: tuple[str, ...] | None = None
    n_items: int | None = None


SUITES = {
    "paslcd-like": SuiteConfig(PASLCD_SCENES, n_reference=40, n_inference=25, instances=2, size=(240, 135)),
    "tiny": SuiteConfig(
        ("Tiny",),
        n_reference=16,
        n_inference=6,
        instances=1,
        size=(128, 72),
        n_points=1500,
        change_types=("add", "remove", "recolor"),
        n_items=12,
    ),
}
#: Inference views are drawn until their changed fraction lies in this range (annotators of
#: PASLCD picked views where the changes are visible).
CHANGED_FRACTION_RANGE = (0.0015, 0.2)
#: ``lighting`` choices of :func:`generate_suite`: the instances each one writes.
LIGHTING_INSTANCES = {"mild": ("Instance_1", "Instance_2"), "harsh": ("Instance_1", "Instance_2", "Instance_3")}


def change_mask(pre: Tracer, post: Tracer, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact change mask at ``camera``: pixel centres whose surface identity differs.

    Returns
    -------
    mask : (H, W) bool
    ids_pre, ids_post : (H, W) int64
        Object-state uids seen before / after the change (0 = nothing).
    """
    a, b = render_ids(pre, camera), render_ids(post, camera)
    return a != b, a, b


def _pick_inference(scene: Scene, pre: Tracer, post: Tracer, rng, size, n: int):
    """``n`` inference cameras whose changed fraction is in :data:`CHANGED_FRACTION_RANGE`."""
    traj = Trajectory(scene, rng, size)
    lo, hi = CHANGED_FRACTION_RANGE
    kept: list[tuple[Camera, np.ndarray, np.ndarray, np.ndarray, float]] = []
    spare: list[tuple[Camera, np.ndarray, np.ndarray, np.ndarray, float]] = []
    for tries, cam in enumerate(traj.candidates(post, "test")):
        mask, a, b = change_mask(pre, post, cam)
        frac = float(mask.mean())
        (kept if lo <= frac <= hi else spare).append((cam, mask, a, b, frac))
        if len(kept) == n or tries > 60 * n:
            break
    spare.sort(key=lambda v: -v[4] if v[4] <= hi else 0)
    views = (kept + spare)[:n]
    # Order along the path like a real capture, then name them.
    views.sort(key=lambda v: np.arctan2(*(v[0].center - scene.target)[1::-1]))
    return [(replace(c, name=f"test_{i:03d}.png"), *rest) for i, (c, *rest) in enumerate(views)]


def _sample_points(renders, cams, images, rng, n_points: int):
    """World points on visible reference surfaces with their rendered colours and source pixels."""
    per = int(np.ceil(n_points / len(cams)))
    pts, cols = [], []
    for r, img in zip(renders, images):
        valid = np.flatnonzero(np.isfinite(r.points[:, 0]))
        pick = rng.choice(valid, size=min(per, len(valid)), replace=False)
        pts.append(r.points[pick])
        ij = np.floor(r.uv[pick]).astype(int)
        cols.append(img[ij[:, 1], ij[:, 0]])
    return np.concatenate(pts)[:n_points], np.concatenate(cols)[:n_points]


def _observations(tracer: Tracer, cams: list[Camera], points: np.ndarray) -> dict[str, np.ndarray]:
    """Per camera, (K, 3) ``(x, y, point_index)`` of the points it sees unoccluded."""
    out = {}
    for cam in cams:
        uv, z = cam.project(points)
        inside = (
            (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        )
        idx = np.flatnonzero(inside)
        delta = points[idx] - cam.center
        # Stop 5 mm short of the point so its own surface does not occlude it.
        scale = 1 - 5e-3 / np.linalg.norm(delta, axis=1, keepdims=True)
        seen = ~tracer.occluded(np.broadcast_to(cam.center, delta.shape), delta * scale, 1.0)
        idx = idx[seen]
        out[cam.name] = np.column_stack([uv[idx], idx])
    return out


def _scene_and_rng(name: str, config: SuiteConfig, seed: int) -> tuple[Scene, np.random.Generator]:
    rng = np.random.default_rng([seed, zlib.crc32(name.encode())])  # scenes do not depend on each other
    scene = build_scene(
        name,
        rng,
        change_types=None if config.change_types is None else list(config.change_types),
        n_items=config.n_items,
    )
    return scene, rng


def rebuild_scene(instance_dir, config: SuiteConfig | None = None) -> tuple[Scene, dict]:
    """The generator's scene of a written instance, and its ``scene.json``.

    Parameters
    ----------
    instance_dir : path
        An instance folder written by :func:`generate_scene`.
    config : SuiteConfig, optional
        The suite it belongs to (default ``SUITES["paslcd-like"]``; the scene's layout depends on
        its change types and item count).

    Raises
    ------
    ValueError
        The folder was written by another generator version, or the rebuilt scene differs from the
        recorded one (another suite configuration).
    """
    meta = json.loads((Path(instance_dir) / "scene.json").read_text())
    if meta.get("generator") != "splatkit.synth" or meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{instance_dir}: scene.json is not from this generator (format {FORMAT_VERSION})")
    scene, _ = _scene_and_rng(meta["scene"], config or SUITES["paslcd-like"], meta["seed"])
    if (len(scene.pre), len(scene.post)) != (meta["n_objects_pre"], meta["n_objects_post"]):
        raise ValueError(f"{instance_dir}: the rebuilt scene has {len(scene.pre)} / {len(scene.post)} objects "
                         f"before / after, scene.json {meta['n_objects_pre']} / {meta['n_objects_post']}: "
                         "pass the suite configuration it was generated with")
    return scene, meta


def generate_scene(name: str, out, config: SuiteConfig, *, seed: int = 0, size=None, bar=None,
                   lighting: str = "mild") -> list[Path]:
    """Generate all instances of one scene into ``out/<name>/Instance_k``; returns their paths.

    ``lighting="harsh"`` adds Instance_3 (see the module docstring). Instances 1 and 2 do not depend
    on it: their random draws come first and Instance_3 draws from its own generator.
    """
    size = tuple(size or config.size)
    scene, rng = _scene_and_rng(name, config, seed)
    pre, post = Tracer(scene.pre, scene.sky), Tracer(scene.post, scene.sky)
    light_inf = random_lighting(rng, scene)
    inference = _pick_inference(scene, pre, post, rng, size, config.n_inference)
    inf_images = []
    for cam, *_ in inference:
        inf_images.append(to_uint8(render_image(post, light_inf, cam).image))
        bar and bar.update(1)
    changes = [c.to_json() for c in scene.changes]
    for c, ch in zip(changes, scene.changes):
        uids = [u for u in (ch.pre_uid, ch.post_uid) if u is not None]
        c["view_fraction"] = {
            cam.name: round(float((m & (np.isin(a, uids) | np.isin(b, uids))).mean()), 6)
            for cam, m, a, b, _ in inference
        }
    common = {"scene": scene, "pre": pre, "inference": inference, "inf_images": inf_images, "changes": changes,
              "light_inf": light_inf, "seed": seed, "size": size, "config": config, "bar": bar}
    paths = []
    first_capture: tuple[list[Camera], np.random.Generator] | None = None
    for k in range(1, config.instances + 1):
        light_ref = light_inf if k == 1 else random_lighting(rng, scene)
        ref_cams = Trajectory(scene, rng, size).path(config.n_reference, pre, "ref")
        if k == 1:  # Instance_3 samples the same surface points: its point draw must see this state
            first_capture = (ref_cams, copy.deepcopy(rng))
        paths.append(_reference_instance(Path(out), f"Instance_{k}", ref_cams, light_ref, rng, **common))
    if lighting == "harsh" and first_capture is not None:
        own = np.random.default_rng([seed, zlib.crc32(name.encode()), 3])
        light_ref = harsh_lighting(own, scene, light_inf)
        ref_cams, point_rng = first_capture
        paths.append(_reference_instance(Path(out), "Instance_3", ref_cams, light_ref, point_rng, **common))
    return paths


def _reference_instance(out: Path, instance: str, ref_cams: list[Camera], light_ref: Lighting,
                        rng: np.random.Generator, *, scene: Scene, pre: Tracer, inference, inf_images, changes,
                        light_inf: Lighting, seed: int, size, config: SuiteConfig, bar) -> Path:
    """Render the reference capture ``ref_cams`` under ``light_ref`` and write ``out/<scene>/<instance>``."""
    renders = []
    for cam in ref_cams:
        renders.append(render_image(pre, light_ref, cam))
        bar and bar.update(1)
    ref_images = [to_uint8(r.image) for r in renders]
    points, colors = _sample_points(renders, ref_cams, ref_images, rng, config.n_points)
    angle, temperature, ambient = lighting_difference(light_inf, light_ref, scene.target)
    meta = {
        "generator": "splatkit.synth",
        "format_version": FORMAT_VERSION,
        "seed": seed,
        "size": list(size),
        "scene": scene.name,
        "instance": instance,
        "environment": scene.environment,
        "capture": scene.capture,
        "same_lighting": instance == "Instance_1",
        "lighting_change": LIGHTING_CHANGE.get(instance, "mild"),
        "lighting": {"reference": light_ref.to_json(), "inference": light_inf.to_json()},
        "lighting_difference": {"dominant_angle_deg": round(angle, 2), "temperature": round(temperature, 4),
                                "ambient_ratio": round(ambient, 4)},
        "n_objects_pre": len(scene.pre),
        "n_objects_post": len(scene.post),
        "changes": changes,
        "views": {cam.name: round(frac, 6) for cam, *_, frac in inference},
    }
    folder = out / scene.name / instance
    _write_instance(folder, ref_cams, ref_images, inference, inf_images, points, colors,
                    _observations(pre, ref_cams, points), meta)
    return folder


def _write_instance(
    folder: Path, ref_cams, ref_images, inference, inf_images, points, colors, obs, meta
) -> None:
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    tmp.chmod(0o755)
    try:
        for cam, img in zip(ref_cams, ref_images):
            save_image(tmp / "images" / cam.name, img)
        for (cam, mask, *_), img in zip(inference, inf_images):
            save_image(tmp / "images" / cam.name, img)
            save_mask(tmp / "gt_mask" / cam.name, mask)
        write_text_model(tmp / "sparse" / "0", ref_cams + [v[0] for v in inference], points, colors, obs)
        (tmp / "scene.json").write_text(json.dumps(meta, indent=1) + "\n")
        if folder.exists():
            shutil.rmtree(folder)
        tmp.rename(folder)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def generate_suite(
    suite: str = "paslcd-like",
    out="datasets/synth-paslcd",
    *,
    seed: int = 0,
    size: tuple[int, int] | None = None,
    scenes: list[str] | None = None,
    progress: bool = True,
    lighting: str = "mild",
) -> Path:
    """Generate a synthetic suite in PASLCD layout.

    Parameters
    ----------
    suite : {"paslcd-like", "tiny"}
        ``paslcd-like``: the 10 PASLCD scene names x 2 instances, 40 reference + 25 inference views.
        ``tiny``: one scene "Tiny", 1 instance, 16 + 6 views at 128x72, changes add/remove/recolour.
    out : str or Path
        Root folder (created).
    seed : int
        Everything is a deterministic function of ``(suite, seed, size)``.
    size : (width, height), optional
        Image size; the suite's default (240x135 or 128x72) when None. Scenes, cameras and changes do
        not depend on it: a larger size renders the same captures with more pixels.
    scenes : list of str, optional
        Generate only these scenes of the suite (each scene is independent of the others).
    progress : bool
        Show a tqdm bar over rendered images.
    lighting : {"mild", "harsh"}
        ``mild``: Instance_1 (the inference lighting) and Instance_2 (another random lighting), as
        PASLCD. ``harsh`` also writes Instance_3: Instance_1's reference capture under a harsh
        relighting (:data:`LIGHTING_INSTANCES`).

    Returns
    -------
    Path
        The root folder.
    """
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; choose one of {', '.join(SUITES)}")
    config = SUITES[suite]
    if lighting not in LIGHTING_INSTANCES:
        raise ValueError(f"unknown lighting {lighting!r}; choose one of {', '.join(LIGHTING_INSTANCES)}")
    if size is not None and (len(size) != 2 or min(size) < 8):
        raise ValueError(f"image size must be (width, height) with both >= 8, got {size}")
    unknown = sorted(set(scenes or ()) - set(config.scenes))
    if unknown:
        raise ValueError(f"suite {suite!r} has no scene(s) {', '.join(unknown)}; "
                         f"its scenes: {', '.join(config.scenes)}")
    chosen = [name for name in config.scenes if not scenes or name in scenes]
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    n_instances = config.instances + (lighting == "harsh")
    total = len(chosen) * (config.n_inference + n_instances * config.n_reference)
    with tqdm(total=total, desc=f"synth {suite}", unit="img", disable=not progress) as bar:
        for name in chosen:
            bar.set_postfix_str(name)
            generate_scene(name, root, config, seed=seed, size=size, bar=bar, lighting=lighting)
    return root
