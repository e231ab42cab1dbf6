"""Dataset statistics of a PASLCD-layout root: the paper's supplementary figure and a table.

(a) per-image changed-area histogram, indoor and outdoor stacked; (b) change-type distribution
(add / remove / move-swap, structural vs surface); (c) how far each instance's reference lighting is
from its inference capture's (lighting change none / mild / harsh: dominant-light angle, colour temperature, ambient
ratio). Areas come from the ``gt_mask`` files, so they work on the real PASLCD; change types and
lighting need the synthetic suite's ``scene.json``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import numpy as np
import pandas as pd

from ..errors import InputError, MissingInputError
from ..io import atomic_output
from .images import IMAGE_EXTENSIONS, load_mask
from .paslcd import iter_instance_dirs

#: PASLCD's scenes by environment (used when an instance has no scene.json).
PASLCD_ENVIRONMENT = {
    **{s: "indoor" for s in ("Cantina", "Lounge", "Printing_area", "Lunch_room", "Meeting_room")},
    **{s: "outdoor" for s in ("Garden", "Pots", "Zen", "Playground", "Porch")},
}
GROUPS = ("add", "remove", "move")
GROUP_LABELS = {"add": "Add", "remove": "Remove", "move": "Move/Swap"}
#: Columns of :attr:`DatasetStats.lighting`.
LIGHTING_COLUMNS = ["scene", "instance", "lighting", "angle_deg", "temperature", "ambient_ratio"]
#: ``scene.json`` ``lighting_difference`` fields, in the order of the last three columns.
LIGHTING_FIELDS = ("dominant_angle_deg", "temperature", "ambient_ratio")
#: Fields of each ``scene.json`` change that the statistics read.
CHANGE_FIELDS = ("type", "group", "category")


@dataclass
class DatasetStats:
    """Tables of a dataset.

    Attributes
    ----------
    images : pandas.DataFrame
        One row per gt mask: ``scene, instance, environment, image, changed_pct`` (percent).
    changes : pandas.DataFrame
        One row per change (per scene, not per instance): ``scene, environment, type, group, category``.
    lighting : pandas.DataFrame
        One row per instance whose ``scene.json`` records its lighting: ``scene, instance, lighting``
        (none / mild / harsh), ``angle_deg`` (between the dominant lights), ``temperature`` (absolute
        difference of colour temperature) and ``ambient_ratio`` (brighter over darker ambient, >= 1).
    """

    images: pd.DataFrame
    changes: pd.DataFrame
    lighting: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=LIGHTING_COLUMNS))


def read_scene_json(path) -> dict:
    """The ``scene.json`` of a synthetic instance, with the fields the statistics use checked.

    Raises
    ------
    MissingInputError
        The file does not exist.
    InputError
        It is not JSON, not an object, or ``environment`` / ``changes`` have the wrong types (named).
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"{path}: no such scene.json")
    fix = "regenerate the instance with `splatkit synth` or delete the file"
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise InputError(f"{path}: not UTF-8 text ({err}); {fix}") from None
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: line {err.lineno} column {err.colno}: not valid JSON ({err.msg}); {fix}") from None
    except RecursionError:
        raise InputError(f"{path}: nested too deeply to be a scene.json; {fix}") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: expected a JSON object, got {type(meta).__name__}; {fix}")
    if not isinstance(meta.get("environment", ""), str):
        raise InputError(f"{path}: 'environment' must be a string, got {meta['environment']!r}; {fix}")
    changes = meta.get("changes", [])
    if not isinstance(changes, list):
        raise InputError(f"{path}: 'changes' must be a list, got {type(changes).__name__}; {fix}")
    for i, change in enumerate(changes):
        if not isinstance(change, dict) or not all(isinstance(change.get(k), str) for k in CHANGE_FIELDS):
            raise InputError(f"{path}: changes[{i}] must be an object with string fields "
                             f"{', '.join(CHANGE_FIELDS)}, got {str(change)[:80]}; {fix}")
    return meta


def collect_stats(root) -> DatasetStats:
    """Read every ``gt_mask`` (and ``scene.json`` where present) under ``root``."""
    rows, change_rows, light_rows, seen = [], [], [], set()
    for inst in iter_instance_dirs(root):
        scene = inst.parent.name
        meta_path = inst / "scene.json"
        meta = read_scene_json(meta_path) if meta_path.is_file() else {}
        env = meta.get("environment", PASLCD_ENVIRONMENT.get(scene, "unknown"))
        for p in sorted((inst / "gt_mask").glob("*")):
            if p.suffix.lower() in IMAGE_EXTENSIONS:
                rows.append((scene, inst.name, env, p.name, 100.0 * float(load_mask(p).mean())))
        difference = meta.get("lighting_difference")
        if isinstance(difference, dict) and all(_is_number(difference.get(k)) for k in LIGHTING_FIELDS):
            light_rows.append((scene, inst.name, str(meta.get("lighting_change", "unknown")),
                               *(float(difference[k]) for k in LIGHTING_FIELDS)))
        if meta.get("changes") and scene not in seen:  # the instances share the changes
            seen.add(scene)
            change_rows += [(scene, env, c["type"], c["group"], c["category"]) for c in meta["changes"]]
    if not rows:
        raise MissingInputError(f"{root}: no gt_mask images found; each instance needs a gt_mask/ folder")
    images = pd.DataFrame(rows, columns=["scene", "instance", "environment", "image", "changed_pct"])
    changes = pd.DataFrame(change_rows, columns=["scene", "environment", "type", "group", "category"])
    return DatasetStats(images, changes, pd.DataFrame(light_rows, columns=LIGHTING_COLUMNS))


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and bool(np.isfinite(value))


def lighting_summary(stats: DatasetStats) -> pd.DataFrame:
    """Per lighting class (none / mild / harsh): instances, mean and range of the angle, mean temperature
    difference, mean and range of the ambient ratio."""
    light = stats.lighting
    if light.empty:
        return pd.DataFrame()
    g = light.groupby("lighting", sort=False)
    return pd.DataFrame({
        "instances": g.size(), "angle_mean": g["angle_deg"].mean(), "angle_min": g["angle_deg"].min(),
        "angle_max": g["angle_deg"].max(), "temperature_mean": g["temperature"].mean(),
        "ambient_mean": g["ambient_ratio"].mean(), "ambient_min": g["ambient_ratio"].min(),
        "ambient_max": g["ambient_ratio"].max(),
    })


def type_table(stats: DatasetStats) -> pd.DataFrame:
    """Counts of changes: rows add/remove/move, columns structural/surface."""
    t = (
        pd.crosstab(stats.changes["group"], stats.changes["category"])
        if len(stats.changes)
        else pd.DataFrame()
    )
    return (
        t.reindex(index=list(GROUPS), columns=["structural", "surface"], fill_value=0).fillna(0).astype(int)
    )


def area_summary(stats: DatasetStats) -> pd.DataFrame:
    """Min / mean / max changed area (percent) per environment and overall."""
    df = stats.images
    groups = [(env, g["changed_pct"]) for env, g in df.groupby("environment")] + [("all", df["changed_pct"])]
    return pd.DataFrame(
        [
            {
                "environment": e,
                "images": len(v),
                "min_pct": v.min(),
                "mean_pct": v.mean(),
                "median_pct": v.median(),
                "max_pct": v.max(),
            }
            for e, v in groups
        ]
    ).set_index("environment")


def plot_area_histogram(stats: DatasetStats, path, bin_pct: float = 1.0) -> Path:
    """Stacked histogram of per-image changed area (indoor, outdoor) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    df = stats.images
    top = max(21.0, float(np.ceil(df["changed_pct"].max() / bin_pct) * bin_pct))
    bins = np.arange(0, top + bin_pct, bin_pct)
    envs = [e for e in ("indoor", "outdoor", "unknown") if (df["environment"] == e).any()]
    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=150)
    ax.hist(
        [df.loc[df["environment"] == e, "changed_pct"] for e in envs],
        bins=bins,  # type: ignore[arg-type]  # the stub omits arrays; matplotlib takes them
        stacked=True,
        label=[e.capitalize() for e in envs],
        edgecolor="white",
        linewidth=0.5,
    )
    ax.set(xlabel="Change area (%)", ylabel="Number of images", title="Per-image change area distribution")
    ax.grid(True, ls="--", alpha=0.5)
    ax.legend()
    fig.tight_layout()
    return _save(fig, path)


def plot_change_types(stats: DatasetStats, path) -> Path:
    """Stacked bars of change types (structural vs surface per add / remove / move-swap) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = type_table(stats)
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=150)
    x = np.arange(len(GROUPS))
    ax.bar(x, t["structural"], label="Structural", width=0.5)
    ax.bar(x, t["surface"], bottom=t["structural"], label="Surface", width=0.5)
    ax.set_xticks(x, [GROUP_LABELS[g] for g in GROUPS])
    ax.set(xlabel="Change type", ylabel="Frequency", title="Change type distribution")
    ax.grid(True, axis="y", ls="--", alpha=0.5)
    ax.legend()
    fig.tight_layout()
    return _save(fig, path)


def plot_lighting(stats: DatasetStats, path) -> Path:
    """Each instance's lighting change as a point (dominant-light angle, ambient ratio), by class, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=150)
    for name, group in stats.lighting.groupby("lighting", sort=False):
        ax.scatter(group["angle_deg"], group["ambient_ratio"], label=str(name), s=28, alpha=0.8)
    ax.set(xlabel="Dominant-light angle (degrees)", ylabel="Ambient ratio (brighter / darker)",
           title="Lighting change, reference vs inference")
    ax.grid(True, ls="--", alpha=0.5)
    ax.legend(title="lighting")
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path) -> Path:
    import matplotlib.pyplot as plt

    path = Path(path)
    try:
        with atomic_output(path, keep_suffix=True) as tmp:
            fig.savefig(tmp)
    finally:
        plt.close(fig)
    return path


def markdown_report(stats: DatasetStats) -> str:
    """The area summary, the change-type table and (where recorded) the lighting table as Markdown."""
    area = area_summary(stats).round(2)
    types = type_table(stats)
    total = max(int(types.values.sum()), 1)
    lines = ["| environment | images | min % | mean % | median % | max % |", "|---|---|---|---|---|---|"]
    lines += [
        f"| {e} | {int(r.images)} | {r.min_pct:.2f} | {r.mean_pct:.2f} | {r.median_pct:.2f} | {r.max_pct:.2f} |"
        for e, r in area.iterrows()
    ]
    lines += ["", "| change | structural | surface | share |", "|---|---|---|---|"]
    lines += [
        f"| {GROUP_LABELS[g]} | {types.loc[g, 'structural']} | {types.loc[g, 'surface']} | "
        f"{100 * types.loc[g].sum() / total:.0f}% |"
        for g in GROUPS
    ]
    lines.append(f"| total | {types['structural'].sum()} | {types['surface'].sum()} | {total} changes |")
    light = lighting_summary(stats)
    if not light.empty:
        lines += ["", "| lighting | instances | angle (deg) | temperature difference | ambient ratio |",
                  "|---|---|---|---|---|"]
        lines += [f"| {name} | {int(r.instances)} | {r.angle_mean:.1f} ({r.angle_min:.1f}-{r.angle_max:.1f}) | "
                  f"{r.temperature_mean:.3f} | {r.ambient_mean:.2f} ({r.ambient_min:.2f}-{r.ambient_max:.2f}) |"
                  for name, r in light.iterrows()]
    return "\n".join(lines) + "\n"


def write_report(root, out_dir, *, prefix: str = "dataset_stats") -> dict[str, Path]:
    """Write ``<prefix>_area.png``, ``<prefix>_types.png``, ``<prefix>_images.csv`` and ``<prefix>.md``, and
    ``<prefix>_lighting.png`` where the instances record their lighting (the synthetic suite)."""
    stats = collect_stats(root)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "area": plot_area_histogram(stats, out / f"{prefix}_area.png"),
        "types": plot_change_types(stats, out / f"{prefix}_types.png"),
        "csv": out / f"{prefix}_images.csv",
        "markdown": out / f"{prefix}.md",
    }
    if not stats.lighting.empty:
        paths["lighting"] = plot_lighting(stats, out / f"{prefix}_lighting.png")
    stats.images.to_csv(paths["csv"], index=False, float_format="%.4f")
    paths["markdown"].write_text(markdown_report(stats))
    return paths


def plot_examples(root, path, *, per_scene: int = 1, max_scenes: int = 6) -> Path:
    """A grid of examples: nearest reference view | inference view | ground-truth mask, one row each.

    The reference view shown is the one whose camera is closest to the inference camera (centre
    distance plus viewing-direction difference), i.e. roughly what a user would compare.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .paslcd import load_instance

    rows = []
    dirs = iter_instance_dirs(root)
    firsts = [d for d in dirs if d.name == "Instance_1"] or dirs  # one instance per scene
    for d in firsts:
        inst = load_instance(d)
        views = [v for v in inst.inference if v.mask_path is not None]
        if not views or not inst.reference:
            continue
        fracs = [cast(np.ndarray, v.gt_mask()).mean() for v in views]  # views with a mask_path: never None
        for k in np.argsort(fracs)[::-1][
            len(views) // 3 : len(views) // 3 + per_scene
        ]:  # typical, not extreme
            v = views[k]
            dist = [
                np.linalg.norm(r.camera.center - v.camera.center)
                + np.linalg.norm(r.camera.R[2] - v.camera.R[2])
                for r in inst.reference
            ]
            rows.append((inst.name, inst.reference[int(np.argmin(dist))], v))
        if len(rows) >= max_scenes:
            break
    if not rows:
        raise FileNotFoundError(f"{root}: no instance with reference views and gt masks")
    fig, axes = plt.subplots(len(rows), 3, figsize=(9, 1.75 * len(rows) + 0.3), dpi=150, squeeze=False)
    for (name, ref, inf), ax in zip(rows, axes):
        ax[0].imshow(ref.image())
        ax[1].imshow(inf.image())
        ax[2].imshow(inf.gt_mask(), cmap="gray", vmin=0, vmax=1)
        ax[0].set_ylabel(name.replace("/Instance_", " #"), fontsize=7)
        for a in ax:
            a.set_xticks([])
            a.set_yticks([])
    for a, title in zip(axes[0], ("reference (nearest view)", "inference", "ground truth")):
        a.set_title(title, fontsize=8)
    fig.tight_layout(pad=0.3)
    return _save(fig, path)
