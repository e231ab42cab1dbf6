"""``splatkit bench instances``: 3D change-instance localisation over a root of finished runs.

For every ``RUNS_ROOT/<Scene>/<Instance>`` folder holding a ``change_3dgs.ply`` (what ``splatkit
detect`` or ``splatkit bench suite`` writes), the changed Gaussians are clustered into change
instances with :func:`splatkit.change_instances.change_instances` (Open3D DBSCAN, oriented boxes) and the
boxes are matched one to one against the true changed-object boxes of the synthetic instance
(:func:`splatkit.change_instances.true_change_boxes` of ``SUITE/<Scene>/<Instance>/scene.json``) at a 3D IoU
threshold (:func:`splatkit.change_instances.match_instances`).

Per run: predicted and true box counts, matches, precision, recall and the mean IoU of the
matches; also the recall over the *visible* true changes only (a change counts as visible when it
covers more than ``--visible-fraction`` of at least one inference view, from the ``view_fraction``
of ``scene.json``; a change seen by no inference view can only be found through the reference
views). Totals are micro-averaged (sums of counts over all runs) and macro-averaged (mean of the
per-run values), over all runs and per instance name; recall is also broken down by change type.

``--figure PNG`` also assembles the qualitative grid row (``RUN/grid/<view>.png``: inference |
rendered ref | M_S | M_F | M_FS | ours | gt) of one inference view of every scene's Instance_1 run
into one tall, labelled figure. The view is the first by name unless ``--figure-view`` names one.
"""

from __future__ import annotations

import fnmatch
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from splatkit.change_instances import EPS_SPACING_FACTOR

#: A true change is "visible" when it covers more than this fraction of one inference view (0.5 %:
#: 162 pixels at 240x135, about 40 at the suite runs' 120x68).
VISIBLE_FRACTION = 0.005
#: Instance whose runs the figure shows (the same lighting as the reference capture).
FIGURE_INSTANCE = "Instance_1"
#: Integer upscaling of the grid pixels in the figure (nearest neighbour).
FIGURE_SCALE = 2


# --------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class InstanceScoring:
    """How the changed Gaussians of a run are clustered into instances and matched to the true boxes.

    Attributes
    ----------
    iou : float
        3D IoU at which a predicted box matches a true one.
    threshold : float
        Change value at which a Gaussian counts as changed.
    min_change_opacity : float
        Minimum change opacity of a changed Gaussian.
    eps_factor : float
        DBSCAN radius as a multiple of the median nearest-neighbour spacing of the changed Gaussians of
        each run (default: the export's).
    min_points : int
        DBSCAN minimum cluster size.
    visible_fraction : float
        A true change is visible when it covers more than this fraction of at least one inference view.
    """

    iou: float = 0.25
    threshold: float = 0.5
    min_change_opacity: float = 0.1
    eps_factor: float = EPS_SPACING_FACTOR
    min_points: int = 10
    visible_fraction: float = VISIBLE_FRACTION


# --------------------------------------------------------------------------- inputs
def _matches(name: str, globs: str) -> bool:
    """Whether ``name`` matches one of the comma-separated ``globs``."""
    return any(fnmatch.fnmatch(name, g.strip()) for g in globs.split(","))


def find_runs(runs_root, pattern: str = "*", exclude: str | None = None) -> list[tuple[str, Path]]:
    """Finished runs under ``runs_root``.

    Parameters
    ----------
    runs_root : path
        ``<runs_root>/<Scene>/<Instance>/change_3dgs.ply``.
    pattern, exclude : str
        Comma-separated globs on ``"<Scene>/<Instance>"``: keep the runs matching one of ``pattern``,
        drop those matching one of ``exclude``.

    Returns
    -------
    list of (str, Path)
        ``("<Scene>/<Instance>", run folder)``, sorted by name.

    Raises
    ------
    FileNotFoundError
        ``runs_root`` is missing or holds no selected run.
    """
    root = Path(runs_root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such runs root")
    runs = []
    for ply in sorted(root.glob("*/*/change_3dgs.ply")):
        name = f"{ply.parent.parent.name}/{ply.parent.name}"
        if _matches(name, pattern) and not (exclude and _matches(name, exclude)):
            runs.append((name, ply.parent))
    if not runs:
        raise FileNotFoundError(f"{root}: no <Scene>/<Instance>/change_3dgs.ply matches {pattern!r} (exclude "
                                f"{exclude!r}); run `splatkit bench suite SUITE --out {root}` first")
    return runs


def scene_json_path(suite, name: str) -> Path:
    """``SUITE/<Scene>/<Instance>/scene.json`` of run ``name`` (or ``SUITE/<Scene>/scene.json``).

    Raises
    ------
    FileNotFoundError
        Neither exists.
    """
    scene, instance = name.split("/")
    for path in (Path(suite) / scene / instance / "scene.json", Path(suite) / scene / "scene.json"):
        if path.is_file():
            return path
    raise FileNotFoundError(f"{Path(suite) / scene / instance}: no scene.json (is --suite the synthetic suite "
                            "the runs were made on? `splatkit synth` writes one per instance)")


def truth_boxes(scene_json) -> list[dict]:
    """True change boxes of a synthetic instance, each with the visibility of its change.

    Every change of ``scene.json`` goes through :func:`splatkit.change_instances.true_change_boxes` on its own,
    so each box keeps the ``view_fraction`` of the change it came from (object names are not unique).

    Parameters
    ----------
    scene_json : path
        A ``scene.json`` of ``splatkit synth``.

    Returns
    -------
    list of dict
        The boxes of ``true_change_boxes`` (same order) plus ``max_view_fraction``: the largest
        fraction of an inference view the change covers (``inf`` when the file does not say).
    """
    from splatkit.change_instances import true_change_boxes

    doc = json.loads(Path(scene_json).read_text())
    if "changes" not in doc:
        raise ValueError(f"{scene_json}: no 'changes' list (expected the format written by `splatkit synth`)")
    out = []
    for change in doc["changes"]:
        fractions = (change.get("view_fraction") or {}).values()
        seen = max(fractions) if fractions else math.inf
        out += [{**box, "max_view_fraction": float(seen)} for box in true_change_boxes({"changes": [change]})]
    return out


# --------------------------------------------------------------------------- scoring
def cluster_run(g, *, threshold: float, min_change_opacity: float, eps_factor: float, min_points: int):
    """Change instances of model ``g`` with a DBSCAN radius relative to its changed-Gaussian spacing.

    Returns
    -------
    instances : list of ChangeInstance
        :func:`splatkit.change_instances.change_instances` of ``g``.
    eps : float or None
        The radius used (None when too few Gaussians are changed to cluster).
    n_changed : int
        Number of changed Gaussians.
    """
    from splatkit.change_instances import EPS_SPACING_FACTOR, change_instances, changed_mask, default_eps

    changed = changed_mask(g, threshold, min_change_opacity)
    if changed.sum() < max(min_points, 2):
        return [], None, int(changed.sum())
    eps = default_eps(g.means.detach().cpu().numpy()[changed]) * eps_factor / EPS_SPACING_FACTOR
    instances = change_instances(g, threshold=threshold, min_change_opacity=min_change_opacity, eps=eps,
                                 min_points=min_points)
    return instances, float(eps), int(changed.sum())


def _ratio(num: float, den: float) -> float:
    """``num / den``; 0/0 is 1 (as in :func:`splatkit.change_instances.match_instances`)."""
    return num / den if den else 1.0


def _f1(precision: float, recall: float) -> float:
    return 2 * precision * recall / (precision + recall) if precision + recall else 0.0


def score_instances(instances, boxes: list[dict], *, iou: float = 0.25, visible_fraction: float = 0.0) -> dict:
    """Scores of change instances against true boxes.

    Parameters
    ----------
    instances : list of ChangeInstance
    boxes : list of dict
        :func:`truth_boxes`; a box without ``max_view_fraction`` counts as visible.
    iou : float
        3D IoU threshold of a match.
    visible_fraction : float
        A box is visible when its ``max_view_fraction`` exceeds this.

    Returns
    -------
    dict
        ``n_pred``, ``n_true``, ``n_visible``, ``matched``, ``matched_visible``, ``precision``,
        ``recall``, ``recall_visible``, ``f1``, ``mean_iou`` (NaN without matches), ``match_ious``
        and ``truth`` (per true box: ``type``, ``object``, ``state``, ``visible``, ``iou`` of its
        match or None).
    """
    from splatkit.change_instances import match_instances

    scores = match_instances(instances, boxes, iou_threshold=iou)
    by_true = {m["true"]: m["iou"] for m in scores["matches"]}
    visible = [b.get("max_view_fraction", math.inf) > visible_fraction for b in boxes]
    matched_visible = sum(1 for k in by_true if visible[k])
    ious = [m["iou"] for m in scores["matches"]]
    truth = [{"type": b.get("type"), "object": b.get("object"), "state": b.get("state"), "visible": vis,
              "iou": by_true.get(k)} for k, (b, vis) in enumerate(zip(boxes, visible))]
    return {"n_pred": len(instances), "n_true": len(boxes), "n_visible": sum(visible), "matched": len(ious),
            "matched_visible": matched_visible, "precision": scores["precision"], "recall": scores["recall"],
            "recall_visible": _ratio(matched_visible, sum(visible)), "f1": scores["f1"],
            "mean_iou": float(np.mean(ious)) if ious else math.nan, "match_ious": ious, "truth": truth}


def score_run(name: str, run_dir, scene_json, params: InstanceScoring = InstanceScoring()) -> dict:
    """One row of the table: :func:`score_instances` of the run's model plus its name and clustering."""
    from splatkit.gaussians import Gaussians

    g = Gaussians.load_ply(Path(run_dir) / "change_3dgs.ply")
    instances, eps, n_changed = cluster_run(g, threshold=params.threshold,
                                            min_change_opacity=params.min_change_opacity,
                                            eps_factor=params.eps_factor, min_points=params.min_points)
    scores = score_instances(instances, truth_boxes(scene_json), iou=params.iou,
                             visible_fraction=params.visible_fraction)
    scene, instance = name.split("/")
    return {"run": name, "scene": scene, "instance": instance, "n_gaussians": len(g), "n_changed": n_changed,
            "eps": eps, **scores}


def _micro(rows: list[dict]) -> dict:
    """Scores from the summed counts of ``rows``; mean IoU over all their matches."""
    n = {k: sum(r[k] for r in rows) for k in ("n_pred", "n_true", "n_visible", "matched", "matched_visible")}
    precision, recall = _ratio(n["matched"], n["n_pred"]), _ratio(n["matched"], n["n_true"])
    ious = [x for r in rows for x in r["match_ious"]]
    return {**n, "precision": precision, "recall": recall, "recall_visible": _ratio(n["matched_visible"],
            n["n_visible"]), "f1": _f1(precision, recall), "mean_iou": float(np.mean(ious)) if ious else math.nan}


def _macro(rows: list[dict]) -> dict:
    """Means of the per-run scores of ``rows`` (mean IoU over the runs with a match)."""
    out = {k: sum(r[k] for r in rows) for k in ("n_pred", "n_true", "n_visible", "matched", "matched_visible")}
    for key in ("precision", "recall", "recall_visible", "f1"):
        out[key] = float(np.mean([r[key] for r in rows]))
    ious = [r["mean_iou"] for r in rows if not math.isnan(r["mean_iou"])]
    out["mean_iou"] = float(np.mean(ious)) if ious else math.nan
    return out


def totals(rows: list[dict]) -> list[dict]:
    """Micro and macro averages over all ``rows`` and over the rows of each instance name.

    Returns
    -------
    list of dict
        ``group`` (``"all"`` or the instance name), ``average`` (``"micro"``/``"macro"``), ``n_runs``
        and the score keys of :func:`score_instances`.
    """
    groups = [("all", rows)] + [(inst, [r for r in rows if r["instance"] == inst])
                                for inst in sorted({r["instance"] for r in rows})]
    out = []
    for group, members in groups:
        for average, fn in (("micro", _micro), ("macro", _macro)):
            out.append({"group": group, "average": average, "n_runs": len(members), **fn(members)})
    return out


def recall_by_type(rows: list[dict]) -> list[dict]:
    """Per change type over all runs: true boxes, visible ones, matched, recall, recall of the visible."""
    out: dict[str, dict] = {}
    for r in rows:
        for t in r["truth"]:
            c = out.setdefault(t["type"], {"type": t["type"], "n_true": 0, "n_visible": 0, "matched": 0,
                                           "matched_visible": 0})
            c["n_true"] += 1
            c["n_visible"] += t["visible"]
            c["matched"] += t["iou"] is not None
            c["matched_visible"] += t["visible"] and t["iou"] is not None
    for c in out.values():
        c["recall"] = _ratio(c["matched"], c["n_true"])
        c["recall_visible"] = _ratio(c["matched_visible"], c["n_visible"])
    return [out[k] for k in sorted(out)]


# --------------------------------------------------------------------------- figure
def figure_runs(runs: list[tuple[str, Path]], instance: str = FIGURE_INSTANCE) -> list[tuple[str, Path]]:
    """``(scene, run folder)`` of each scene's ``instance`` run, scenes sorted by name."""
    return sorted((name.split("/")[0], d) for name, d in runs if name.split("/")[1] == instance)


def grid_image(run_dir, view: str | None = None) -> tuple[str, Path]:
    """``(view stem, path)`` of the qualitative grid row of a run: ``view``, or the first by name.

    Raises
    ------
    FileNotFoundError
        The run has no ``grid/`` images, or none for ``view``.
    """
    grid = Path(run_dir) / "grid"
    if view is not None:
        path = grid / f"{Path(view).stem}.png"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no grid image for view {view!r}")
        return path.stem, path
    paths = sorted(grid.glob("*.png"))
    if not paths:
        raise FileNotFoundError(f"{grid}: no qualitative grid images (written by `splatkit detect`)")
    return paths[0].stem, paths[0]


def _load_rows(entries: list[tuple[str, Path]]) -> list[np.ndarray]:
    """The grid PNGs as (H, W, 3) uint8, resized (nearest) to the first one's size where they differ."""
    from PIL import Image

    images = [Image.open(path).convert("RGB") for _, path in entries]
    size = images[0].size
    return [np.asarray(im if im.size == size else im.resize(size, Image.Resampling.NEAREST)) for im in images]


def suite_figure(runs: list[tuple[str, Path]], path, *, view: str | None = None,
                 scale: int = FIGURE_SCALE) -> dict:
    """One tall figure of the qualitative grid row of every scene's Instance_1 run.

    Parameters
    ----------
    runs : list of (str, Path)
        :func:`find_runs`; the ``Instance_1`` run of each scene is shown, scenes by name.
    path : path
        PNG to write.
    view : str, optional
        Inference view stem of every row; default the first grid image of each run by name.
    scale : int
        Integer upscaling of the grid pixels (nearest neighbour).

    Returns
    -------
    dict
        ``path`` and ``rows`` (``scene``, ``view``, ``grid`` path per row).

    Raises
    ------
    FileNotFoundError
        No Instance_1 run, or a run without the grid image.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from splatkit.report import GRID_COLUMNS

    scenes = figure_runs(runs)
    if not scenes:
        raise FileNotFoundError(f"--figure: no {FIGURE_INSTANCE} run to show")
    entries = [(scene, *grid_image(d, view)) for scene, d in scenes]
    images = _load_rows([(v, p) for _, v, p in entries])
    h, w = images[0].shape[0] * scale, images[0].shape[1] * scale
    left, top, gap, dpi = 130, 28, 6, 100
    fig_w, fig_h = left + w + 4, top + len(images) * (h + gap)
    fig = plt.figure(figsize=(fig_w / dpi, fig_h / dpi), dpi=dpi)
    for k, ((scene, stem, _), image) in enumerate(zip(entries, images)):
        y = fig_h - top - k * (h + gap) - h
        ax = fig.add_axes((left / fig_w, y / fig_h, w / fig_w, h / fig_h))
        ax.imshow(image, interpolation="nearest")
        ax.set_axis_off()
        fig.text((left - 8) / fig_w, (y + h / 2) / fig_h, f"{scene}\n{stem}", ha="right", va="center", fontsize=9)
    tile = (images[0].shape[1] - 2 * (len(GRID_COLUMNS) - 1)) / len(GRID_COLUMNS)  # 2 px gaps in the grid
    for c, label in enumerate(GRID_COLUMNS):
        x = left + scale * (c * (tile + 2) + tile / 2)
        fig.text(x / fig_w, (fig_h - top / 2) / fig_h, label, ha="center", va="center", fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, metadata={"Software": None})
    plt.close(fig)
    return {"path": str(path), "rows": [{"scene": s, "view": v, "grid": str(p)} for s, v, p in entries]}


# --------------------------------------------------------------------------- outputs
_RUN_COLUMNS = ("run", "n_changed", "n_pred", "n_true", "n_visible", "matched", "precision", "recall",
                "recall_visible", "f1", "mean_iou")
_TOTAL_COLUMNS = ("group", "average", "n_runs", "n_pred", "n_true", "n_visible", "matched", "precision", "recall",
                  "recall_visible", "f1", "mean_iou")


def markdown(result: dict) -> str:
    """The result as Markdown: the command first, then the totals, per-type recall and per-run tables."""
    import pandas as pd

    from splatkit.eval import to_markdown

    p = result["params"]
    lines = [*([f"Command: `{result['command']}`", ""] if result.get("command") else []),
             "# 3D change-instance localisation", "",
             f"DBSCAN of the Gaussians with change >= {p['threshold']} and change opacity >= "
             f"{p['min_change_opacity']} (radius {p['eps_factor']} x the median nearest-neighbour spacing of "
             f"each run's changed Gaussians, min {p['min_points']} points); oriented boxes matched one to one to "
             f"the true changed-object boxes of scene.json at 3D IoU >= {p['iou']}. `recall_visible`: recall over "
             f"the true changes covering more than {p['visible_fraction']} of at least one inference view. "
             "Micro: from the summed counts; macro: mean of the per-run values.", "",
             "## Totals", "", to_markdown(pd.DataFrame(result["totals"], columns=_TOTAL_COLUMNS)), "",
             "## Recall by change type (all runs)", "", to_markdown(pd.DataFrame(result["by_type"])), "",
             "## Per run", "", to_markdown(pd.DataFrame(result["runs"], columns=_RUN_COLUMNS))]
    if result.get("figure"):
        lines += ["", f"Figure: `{result['figure']['path']}` (view of each row: "
                  + ", ".join(f"{r['scene']} {r['view']}" for r in result["figure"]["rows"]) + ")"]
    return "\n".join(lines) + "\n"


def output_stem(out) -> Path:
    """The stem of the ``.json`` / ``.md`` outputs: ``out`` without a ``.json`` / ``.md`` suffix."""
    out = Path(out)
    return out.with_suffix("") if out.suffix.lower() in (".json", ".md") else out


def bench_instances(runs_root, suite, params: InstanceScoring = InstanceScoring(), *,
                    out="benchmarks/results/instances", instances: str = "*", exclude: str | None = None,
                    figure=None, figure_view: str | None = None, command: str | None = None,
                    progress: bool = False) -> dict:
    """Score every selected run of ``runs_root`` against its synthetic truth; write ``OUT.json`` and ``OUT.md``.

    Parameters
    ----------
    runs_root : path
        Runs: ``RUNS_ROOT/<Scene>/<Instance>/change_3dgs.ply``.
    suite : path
        The synthetic suite the runs were made on: ``SUITE/<Scene>/<Instance>/scene.json``.
    params : InstanceScoring
        Clustering and matching parameters.
    out : path
        Output stem (a ``.json`` / ``.md`` suffix is dropped, :func:`output_stem`).
    instances, exclude : str
        Comma-separated globs on ``"<Scene>/<Instance>"`` of the runs to score / to leave out (:func:`find_runs`).
    figure : path, optional
        Also write the qualitative figure here (:func:`suite_figure`).
    figure_view : str, optional
        Inference view shown in the figure (default: the first grid image by name).
    command : str, optional
        The command line recorded in the JSON and at the top of the Markdown.
    progress : bool
        Print one line per scored run.

    Returns
    -------
    dict
        What ``OUT.json`` holds (before NaN becomes null): ``command``, ``runs_root``, ``suite``,
        ``params``, ``totals``, ``by_type``, ``runs``, ``figure`` when asked, ``provenance``,
        ``git_commit`` and ``git_dirty``.
    """
    from splatkit.eval import json_value
    from splatkit.io import write_json_atomic, write_text_atomic
    from splatkit.provenance import provenance

    runs = find_runs(runs_root, instances, exclude)
    rows = []
    for k, (name, run_dir) in enumerate(runs, 1):
        rows.append(score_run(name, run_dir, scene_json_path(suite, name), params))
        r = rows[-1]
        if progress:
            print(f"[{k}/{len(runs)}] {name}: {r['n_pred']} box(es), {r['matched']}/{r['n_true']} true matched, "
                  f"precision {r['precision']:.3f}, recall {r['recall']:.3f}", flush=True)
    result = {"command": command, "runs_root": str(runs_root), "suite": str(suite),
              "params": asdict(params), "totals": totals(rows), "by_type": recall_by_type(rows), "runs": rows}
    if figure:
        result["figure"] = suite_figure(runs, figure, view=figure_view)
    prov = provenance(params)
    result.update(provenance=prov, git_commit=prov["git_commit"], git_dirty=prov["git_dirty"])
    stem = output_stem(out)
    clean = json.loads(json.dumps(result, default=json_value), parse_constant=lambda c: None)
    write_json_atomic(stem.with_name(stem.name + ".json"), clean)
    write_text_atomic(stem.with_name(stem.name + ".md"), markdown(result))
    return result
