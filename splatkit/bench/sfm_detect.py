"""``splatkit bench sfm --detect``: the change pipeline on SfM poses vs true poses, scored on the same views.

The change pipeline (:func:`splatkit.detect`, the code path of ``splatkit detect`` and
``splatkit bench suite``) runs on the SfM instance and on the true-pose instance with identical settings.
Both runs are scored on the same inference views, the ones SfM registered, and ``OUT/sfm_detect.{md,json}``
put each method's mIoU / F1 side by side with the relative difference of the SfM run. The registration
itself is :mod:`splatkit.bench.sfm`.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pandas as pd

from splatkit.change import DetectConfig
from splatkit.datasets.paslcd import Instance
from splatkit.eval import json_value, to_markdown

#: The two runs of an instance: true poses, SfM poses.
SIDES = ("true", "sfm")
#: Scores compared, with their table labels.
METRICS = {"miou": "mIoU", "mf1": "F1"}
#: Methods of the Markdown table besides the run's final one (the JSON holds every method).
TABLE_METHODS = ("Feature Diff", "Per-view F&S")
#: Target of the benchmark: the final method on SfM poses within this many % of the true-pose result, on average.
TARGET_PCT = 10.0


def load_for_detect(instance_dir, config: DetectConfig) -> Instance:
    """The instance as :func:`splatkit.detect` loads it (same downscale)."""
    from splatkit.api import resolve_downscale
    from splatkit.datasets.paslcd import load_instance

    return load_instance(instance_dir, downscale=resolve_downscale(config, Path(instance_dir)))


def _image_size(path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as image:
        return image.size


def check_masks_align(sfm: Instance, truth: Instance) -> None:
    """Raise ``ValueError`` unless the SfM instance's inference images line up with their gt masks.

    Every inference view needs a gt mask of its stem, and its (undistorted) image the size of the
    original image: the masks are drawn on the originals, so a cropped undistortion (``register``
    without ``keep_size``) or a renamed image would shift or lose them.
    """
    original = {Path(v.name).stem: _image_size(v.image_path) for v in truth.inference}
    bad = []
    for view in sfm.inference:
        stem, size = Path(view.name).stem, _image_size(view.image_path)
        if view.mask_path is None or stem not in original:
            bad.append(f"{view.name}: no gt_mask/{stem}.* or no original image of that stem")
        elif size != original[stem]:
            bad.append(f"{view.name}: {size[0]}x{size[1]}, the original is {original[stem][0]}x{original[stem][1]}")
    if bad:
        raise ValueError(f"{sfm.root}: {len(bad)} registered image(s) do not line up with their gt masks "
                         f"({'; '.join(bad[:3])})")


def common_views(truth: Instance, sfm: Instance) -> list[str]:
    """Stems of the inference views that both instances hold with a ground-truth mask, sorted."""

    def stems(instance: Instance) -> set[str]:
        return {Path(v.name).stem for v in instance.inference if v.mask_path is not None}

    common = sorted(stems(truth) & stems(sfm))
    if not common:
        raise ValueError(f"{sfm.root}: no registered inference view has a ground-truth mask")
    return common


def restrict_ground_truth(instance: Instance, stems) -> Instance:
    """A copy of ``instance`` whose inference views outside ``stems`` carry no gt mask.

    :func:`splatkit.report.evaluate_run` scores only views with a mask, so this limits the
    evaluation to ``stems`` while the views (and their order) stay those the run was made with.
    """
    keep = set(stems)
    views = [v if Path(v.name).stem in keep else replace(v, mask_path=None) for v in instance.inference]
    return replace(instance, inference=views)


def score_run(instance: Instance, run_dir, config: DetectConfig, stems) -> dict[str, dict]:
    """Scores per method of a finished detect run, on the inference views ``stems`` only.

    The pipeline is re-entered on ``run_dir``: every stage is a cache hit of the run
    :func:`splatkit.detect` just made, so this only reloads its models and
    renders the masks again.

    Returns
    -------
    dict
        Method -> :func:`splatkit.eval.summarize` dict (``n_images``, ``miou``, ``mf1``, ...).
    """
    from splatkit.change import Pipeline
    from splatkit.report import evaluate_run

    config = config.resolved(instance)
    result = Pipeline(instance, run_dir, config, progress=False).run()
    table = evaluate_run(result, restrict_ground_truth(instance, stems), config)
    assert table is not None, "the restricted instance has no ground truth"
    return {r.pop("method"): r for r in table.to_dict(orient="records")}


#: Detect settings added after runs were first recorded, with the behaviour those runs had.
BEFORE_RECORDED = {"change_target": "continuous", "change_schedule": "restart", "hull_seeds": False,
                   "init_points": "sparse"}


def check_reusable(run_dir, config: DetectConfig, instance_dir) -> None:
    """Raise ``ValueError`` when ``run_dir`` holds a run whose recorded settings differ from ``config``.

    Its stages would be recomputed and its outputs overwritten (a ``bench suite`` folder given as
    ``--true-runs`` with other options). A run records its settings with the ``"auto"`` ones decided
    for its instance, so ``config`` is decided for ``instance_dir`` the same way before they are
    compared. A setting older runs did not record is compared with the value they had
    (:data:`BEFORE_RECORDED`); settings recorded by older runs only are not compared.
    """
    path = Path(run_dir) / "metrics.json"
    if not path.is_file():
        return
    done = {**BEFORE_RECORDED, **json.loads(path.read_text()).get("config", {})}
    loaded = load_for_detect(instance_dir, config)
    config = config.resolved(loaded)
    if config.downscale == "auto":
        from splatkit.api import resolve_downscale

        config = replace(config, downscale=resolve_downscale(config, Path(instance_dir)))
    now = json.loads(json.dumps(config.to_dict(), default=str))
    diff = [f"{k} {done[k]!r} there, {now[k]!r} now" for k in sorted(done.keys() & now.keys()) if done[k] != now[k]]
    if diff:
        raise ValueError(f"{run_dir} holds a run made with other settings ({'; '.join(diff)}): pass the same detect "
                         "options or another --true-runs, or it would be recomputed and overwritten")


def detect_pair(row: dict, config: DetectConfig, true_run, sfm_run) -> dict:
    """Run detect on the true-pose and the SfM instance of a row; score both on the same views.

    Both runs use the same configuration (``config``) through :func:`splatkit.detect`
    (each run folder gets the full outputs of ``splatkit detect``, scored on all of its views) and
    are then scored on the inference views SfM registered (:func:`common_views`).

    Parameters
    ----------
    row : dict
        A :func:`register_row` (``truth_dir``, ``instance_dir``).
    config : DetectConfig
        The detect configuration.
    true_run, sfm_run : Path
        Run folders.

    Returns
    -------
    dict
        ``true_run``, ``sfm_run``, ``views`` (stems scored) and ``true`` / ``sfm`` (method ->
        scores, :func:`score_run`); or ``error`` when a run failed.
    """
    import splatkit

    dirs = {"true": Path(row["truth_dir"]), "sfm": Path(row["instance_dir"])}
    runs = {"true": Path(true_run), "sfm": Path(sfm_run)}
    out: dict = {f"{side}_run": str(runs[side]) for side in SIDES}
    try:
        loaded = {side: load_for_detect(dirs[side], config) for side in SIDES}
        check_masks_align(loaded["sfm"], loaded["true"])
        views = common_views(loaded["true"], loaded["sfm"])
        for side in SIDES:
            splatkit.detect(dirs[side], out=runs[side], config=config, progress=False)
        out.update(views=views, **{side: score_run(loaded[side], runs[side], config, views) for side in SIDES})
    except ValueError as err:  # one failing instance must not hide the others' numbers
        out["error"] = str(err)
    return out


def relative_pct(true: float, sfm: float) -> float:
    """Relative difference of the SfM score against the true-pose one, %: ``100 (sfm - true) / true``.

    NaN when the true-pose score is 0 (or either is NaN / missing).
    """
    if true is None or sfm is None or not true or math.isnan(true) or math.isnan(sfm):
        return float("nan")
    return 100.0 * (sfm - true) / true


def _metric_columns() -> list[str]:
    return [f"{k}_{part}" for k in METRICS for part in (*SIDES, "rel_pct")]


def comparison_table(rows: list[dict]) -> pd.DataFrame:
    """Long table: one row per (instance, method) scored on both runs.

    Columns: ``instance``, ``method``, ``n_views_true``, ``n_views_sfm`` (views each run was
    scored on), and per metric ``<k>_true``, ``<k>_sfm``, ``<k>_rel_pct`` (:func:`relative_pct`).
    """
    records = []
    for row in rows:
        det = row.get("detect", {})
        for method, true in det.get("true", {}).items():
            sfm = det["sfm"].get(method)
            if sfm is None:
                continue
            rec = {"instance": row["instance"], "method": method, "n_views_true": true["n_images"],
                   "n_views_sfm": sfm["n_images"]}
            for k in METRICS:
                rec.update({f"{k}_true": true[k], f"{k}_sfm": sfm[k], f"{k}_rel_pct": relative_pct(true[k], sfm[k])})
            records.append(rec)
    return pd.DataFrame(records, columns=["instance", "method", "n_views_true", "n_views_sfm", *_metric_columns()])


def average_rows(long: pd.DataFrame) -> pd.DataFrame:
    """Per method: both runs' means over the instances of ``long``, and the relative difference of the means."""
    sides = [f"{k}_{s}" for k in METRICS for s in SIDES]
    mean = long.groupby("method", sort=False)[sides].mean()
    views = long.groupby("method", sort=False)[["n_views_true", "n_views_sfm"]].sum()
    avg = views.join(mean).reset_index()
    for k in METRICS:
        avg[f"{k}_rel_pct"] = [relative_pct(t, s) for t, s in zip(avg[f"{k}_true"], avg[f"{k}_sfm"])]
    avg.insert(0, "instance", "Average")
    return avg[long.columns]


def table_methods(methods: list[str]) -> list[str]:
    """The Markdown table's methods: :data:`TABLE_METHODS` present, then the run's final method."""
    return list(dict.fromkeys([m for m in methods if m in TABLE_METHODS] + methods[-1:]))


def _pct(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{value:+.1f}%"


def _pair_cell(rec, k: str) -> str:
    return f"{rec[f'{k}_true']:.3f} / {rec[f'{k}_sfm']:.3f} ({_pct(rec[f'{k}_rel_pct'])})"


def _pose_cell(row: dict, key: str, scale: float = 1.0) -> str:
    if "error" in row:
        return "-"
    return f"{scale * row['reference'][key]:.2f} / {scale * row['inference'][key]:.2f}"


def _instance_cells(row: dict, scores: pd.DataFrame, methods: list[str]) -> dict[str, str]:
    """One instance's Markdown row: registration, pose errors, ``true / SfM (rel %)`` per method and metric."""
    registered = "error" not in row
    by_method = {rec["method"]: rec for rec in scores.to_dict(orient="records")}
    cells = {
        "instance": row["instance"],
        "ref registered": f"{row['n_reference']}/{row['n_reference_total']}" if registered else "failed",
        "inf registered": f"{row['n_inference']}/{row['n_inference_total']}" if registered else "failed",
        "views scored": str(len(row["detect"]["views"])) if by_method else "-",
        "rot. error ref / inf (deg)": _pose_cell(row, "rotation_deg_median"),
        "centre error ref / inf (% extent)": _pose_cell(row, "center_rel_median", 100.0),
    }
    for m in methods:
        for k, label in METRICS.items():
            cells[f"{m} {label}"] = _pair_cell(by_method[m], k) if m in by_method else "failed"
    return cells


def _average_cells(long: pd.DataFrame, methods: list[str]) -> dict[str, str]:
    avg = {rec["method"]: rec for rec in average_rows(long).to_dict(orient="records")}
    cells = {"instance": "Average", "views scored": str(int(long.groupby("instance")["n_views_sfm"].first().sum()))}
    cells.update({f"{m} {label}": _pair_cell(avg[m], k) for m in methods for k, label in METRICS.items()})
    return cells


def markdown_rows(rows: list[dict], long: pd.DataFrame, methods: list[str]) -> pd.DataFrame:
    """The per-instance Markdown table (string cells), with the average row last."""
    cells = [_instance_cells(row, long[long["instance"] == row["instance"]], methods) for row in rows]
    if not long.empty:
        cells.append(_average_cells(long, methods))
    return pd.DataFrame(cells).fillna("")


#: How each side's 3DGS_ref is initialised, per ``--init-points`` (the caption says it).
INIT_NOTES = {
    "auto": " (`--init-points auto`: the SfM run starts 3DGS_ref from SfM's points plus interpolated surface points, "
            "the true-pose run from the instance's own points)",
    "sparse": " (`--init-points sparse`: each run starts 3DGS_ref from its instance's points)",
    "interpolated": " (`--init-points interpolated`: both runs add interpolated surface points to their instance's)",
}


def caption(rows: list[dict], long: pd.DataFrame, init_points: str = "interpolated") -> str:
    """What the table shows, how the views are chosen and which instances the average covers."""
    n_ok = long["instance"].nunique() if not long.empty else 0
    return (
        "Each cell is `true-pose run / SfM run (relative difference of the SfM run, %)`. Both runs of an instance "
        f"are made with the same detect options{INIT_NOTES[init_points]} and scored on the same inference views: "
        "those SfM registered "
        "(`views scored`), so images SfM could not register are left out of the true-pose score too. Pose errors "
        "are medians after a Sim(3) alignment of the camera centres, for the reference / inference images. "
        f"Average: means over the {n_ok} instance(s) with both runs and the relative difference of those means"
        + (f"; {len(rows) - n_ok} failed instance(s) are not in it." if len(rows) > n_ok else ".")
    )


def target_line(long: pd.DataFrame) -> str:
    """Whether the final method's average relative difference is within :data:`TARGET_PCT` (mIoU and F1)."""
    final = average_rows(long).iloc[-1]
    diffs = [final[f"{k}_rel_pct"] for k in METRICS]
    met = all(abs(d) <= TARGET_PCT for d in diffs)  # NaN (a true-pose score of 0) never meets it
    scores = ", ".join(f"{label} {_pct(d)}" for label, d in zip(METRICS.values(), diffs))
    return (f"Target: {final['method']} on SfM poses within {TARGET_PCT:g}% of the true-pose result on average: "
            f"{scores}: {'met' if met else 'not met'}.")


def failures(rows: list[dict]) -> list[str]:
    """``instance: what failed`` for every instance without both runs."""
    out = []
    for row in rows:
        if "error" in row:
            out.append(f"{row['instance']}: registration failed: {row['error']}")
        elif "error" in row.get("detect", {}):
            out.append(f"{row['instance']}: detect failed: {row['detect']['error']}")
    return out


def detect_markdown(rows: list[dict], long: pd.DataFrame, command: str, init_points: str = "interpolated") -> str:
    """``sfm_detect.md``: the command, the caption, the per-instance table and the failures."""
    methods = table_methods(list(dict.fromkeys(long["method"]))) if not long.empty else []
    md = ["```", command, "```", "", "# Change detection on SfM poses vs true poses", "",
          caption(rows, long, init_points), "",
          to_markdown(markdown_rows(rows, long, methods))]
    if not long.empty:
        md += [target_line(long), ""]
    fails = failures(rows)
    if fails:
        md += ["Failed:", "", *(f"- {f}" for f in fails), ""]
    md.append("Every method's numbers (also Change-3DGS without +aug / +alpha) are in `sfm_detect.json`.")
    return "\n".join(md) + "\n"


def _json_safe(obj):
    """Nested dicts / lists with NaN as None (JSON has no NaN) and numpy scalars as Python ones."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return json_value(obj)


def write_detect_report(rows: list[dict], out, config: DetectConfig, command: str) -> str:
    """Write ``out/sfm_detect.md`` and ``out/sfm_detect.json``; returns the Markdown."""
    from splatkit.io import write_text_atomic

    long = comparison_table(rows)
    init_points = config.init_points
    md = detect_markdown(rows, long, command, init_points)
    from splatkit.provenance import provenance

    prov = provenance(config)
    doc = {
        "git_commit": prov["git_commit"],
        "git_dirty": prov["git_dirty"],
        "provenance": prov,
        "command": command,
        "caption": caption(rows, long, init_points),
        "settings": config.to_dict(),
        "comparison": long.to_dict(orient="records"),
        "average": average_rows(long).to_dict(orient="records") if not long.empty else [],
        "failed": failures(rows),
        "instances": rows,
    }
    write_text_atomic(Path(out) / "sfm_detect.md", md)
    write_text_atomic(Path(out) / "sfm_detect.json", json.dumps(_json_safe(doc), indent=1, default=str) + "\n")
    return md


